"""The per-agent tick: one control step of robot k from the information it really has.

Inputs are robot k's own mocap pose and, for each peer heard from, the peer's last published
position and estimator state. Robot k keeps only peers within ρ2 (its neighbours N_k, II.3),
runs one step of the Yang et al. λ2 estimator, and computes (Poonawala et al. IV.16)

    τ_k = −k_c β2(λ̂2) g_k − k_f (x_k − x_kd) − k_a ∇_{x_k} V_a,

then maps τ_k to unicycle (v, ω) with IV.18–IV.20 (corrected sign). The robot holds still until
its estimate has settled (release test, docs/maths.md §1.3) and while its own pose is unusable.

Everything is batched over agents (leading axis B): the simulator passes the whole fleet at
once, the agent process passes B = 1 through `agent_tick`. Both run the very same operations.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cache
from typing import Literal

import numpy as np
import numpy.typing as npt
from fiedler.agent.core import kernels
from fiedler.agent.core.connectivity import det_gain, global_logdet_gradient
from fiedler.agent.core.estimator import (
    EstimatorGains,
    consensus_weights,
    estimator_matrices,
    estimator_step,
    initial_estimator_state,
    lambda2_estimate,
)
from fiedler.agent.core.graph import bump_value
from fiedler.agent.core.health import (  # noqa: F401  (re-exported: tick's public names)
    HEALTH_AUDIT,
    HEALTH_DISAGREE,
    HEALTH_DISCONNECTED,
    HEALTH_INCOMPLETE,
    HEALTH_NAMES,
    HEALTH_RESET,
    HEALTH_STALE,
    health_event,
    health_names,
)
from fiedler.agent.core.power import seed_state
from fiedler.agent.core.record import record

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

FAR = 1.0e6  # [m] where invalid peers are parked so they never count as neighbours
COMPACT_ABOVE = 16  # peers: above this many, drop those out of reach before the O(m³) work
SPLIT_BUMP_ABOVE = 2048  # distance-matrix entries: above this, ψ'/ψ on the k–j row only


@dataclass(frozen=True, slots=True)
class TickParams:
    """Everything the tick needs besides its inputs; floats and small arrays, built once.

    Per-robot fields (robot_ids, goals, has_goal, pinned) have the batch length B.
    """

    robot_ids: tuple[int, ...]
    goals: FloatArray  # (B, 2) [m]
    has_goal: BoolArray  # (B,)
    pinned: BoolArray  # (B,)
    mode: Literal["decentralized", "centralized", "logdet"]
    k_c: float
    k_f: float
    k_a: float
    K_theta: float
    k_p: float
    alpha_bar: float
    alpha_bar_det: float
    alpha_lower: float
    rho1: float
    rho2: float
    R: float
    r: float
    lambda_floor: float
    local_graph: Literal["induced", "star"]
    weight_floor: float
    v_max: float
    omega_max: float
    gains: EstimatorGains
    substeps: int
    consensus: Literal["smooth", "binary", "weighted"]
    consensus_rho1: float
    dt: float
    hold_ticks: int
    window_ticks: int
    tolerance: float
    neighbor_tolerance: float
    kind: Literal["linkstate", "yang", "power"] = "linkstate"
    health_tolerance: float = 0.2
    audit: bool = True
    audit_tolerance: float = 0.3
    v_sign: float = 1.0  # −1 reproduces the printed (wrong) sign of IV.20: negative tests only
    formation_gain: FloatArray = field(init=False)  # (B, 1): −k_f where a goal exists, else 0
    movable: BoolArray = field(init=False)  # (B,): not pinned
    est_matrices: tuple[FloatArray, FloatArray] = field(init=False)
    est_restart: FloatArray = field(init=False)  # (B, 5): where a diverged estimator restarts
    kernel_args: tuple[float, ...] = field(init=False)  # scalars of kernels.tick_terms
    no_tau_c: FloatArray = field(init=False)  # (B, 2) zeros: τ_c input of the decentralized law
    no_beta: FloatArray = field(init=False)  # (B,) zeros
    fgain: FloatArray = field(init=False)  # (B,) formation_gain as a flat array
    all_ok: BoolArray = field(init=False)  # (B,) True, read-only: every own pose usable
    no_reset: BoolArray = field(init=False)  # (B,) False, read-only: no estimator restarted
    no_obstacles: FloatArray = field(init=False)  # (B, 0, 2)

    def __post_init__(self) -> None:
        object.__setattr__(self, "formation_gain", np.where(self.has_goal, -self.k_f, 0.0)[:, None])
        object.__setattr__(self, "movable", ~self.pinned)
        object.__setattr__(self, "est_matrices", estimator_matrices(self.gains))
        # ±0.5 by id parity: non-zero and not a constant vector, so the power iteration escapes.
        y0 = np.array([0.5 if rid % 2 else -0.5 for rid in self.robot_ids])
        restart = np.zeros((len(self.robot_ids), 5))
        restart[:, 0], restart[:, 1], restart[:, 2] = y0, y0, y0 * y0
        object.__setattr__(self, "est_restart", restart)
        object.__setattr__(self, "kernel_args", tuple(float(v) for v in (
            self.rho1, self.rho2, self.r, self.R, self.k_c, self.k_a, self.alpha_bar,
            self.lambda_floor, self.weight_floor, self.k_p, self.K_theta, self.v_max,
            self.omega_max, self.v_sign)))
        object.__setattr__(self, "no_tau_c", np.zeros((len(self.robot_ids), 2)))
        object.__setattr__(self, "no_beta", np.zeros(len(self.robot_ids)))
        object.__setattr__(self, "fgain", np.ascontiguousarray(self.formation_gain[:, 0]))
        all_ok = np.ones(len(self.robot_ids), dtype=bool)
        all_ok.flags.writeable = False
        object.__setattr__(self, "all_ok", all_ok)
        no_reset = np.zeros(len(self.robot_ids), dtype=bool)
        no_reset.flags.writeable = False
        object.__setattr__(self, "no_reset", no_reset)
        object.__setattr__(self, "no_obstacles", np.zeros((len(self.robot_ids), 0, 2)))
        object.__setattr__(self, "goals", np.ascontiguousarray(self.goals, dtype=np.float64))

    def agent(self, k: int) -> TickParams:
        """The parameters of batch row k alone (B = 1)."""
        return replace(
            self,
            robot_ids=(self.robot_ids[k],),
            goals=self.goals[k : k + 1],
            has_goal=self.has_goal[k : k + 1],
            pinned=self.pinned[k : k + 1],
        )

    def with_printed_iv20_sign(self) -> TickParams:
        """The same parameters with the paper's printed IV.20 sign (v = −k_p cos e ‖τ‖)."""
        return replace(self, v_sign=-1.0)


@record
class AgentState:
    """What an agent carries from one tick to the next (batched over B agents)."""

    est: FloatArray  # (B, 5) estimator state (y, z1, z2, w1, w2)
    released: BoolArray  # (B,) latched once the release test passes
    hist: FloatArray  # (B, W) ring buffer of the last W new λ̂2 (the release window)
    ticks: int  # ticks done so far
    n_new: npt.NDArray[np.int64]  # (B,) new estimates so far (ticks, or Yang rounds)


def initial_agent_state(params: TickParams, seed: int) -> AgentState:
    """Random y_k(0) ~ U(−1, 1) from rng([seed, id]): the same for simulator and agent process."""
    first = seed_state if params.kind == "power" else initial_estimator_state
    est = np.stack([first(np.random.default_rng([seed, rid])) for rid in params.robot_ids])
    b = len(params.robot_ids)
    return AgentState(
        est=est,
        released=np.zeros(b, dtype=bool),
        hist=np.full((b, params.window_ticks), np.nan),
        ticks=0,
        n_new=np.zeros(b, dtype=np.int64),
    )


@record
class FleetDiagnostics:
    """Per-agent diagnostics of one tick, batched (arrays of length B)."""

    lambda2_hat: FloatArray
    lambda2_used: FloatArray
    beta2: FloatArray
    n_neighbors: npt.NDArray[np.int64]
    released: BoolArray
    pose_ok: BoolArray
    tau_c: FloatArray  # (B, 2)
    tau_f: FloatArray
    tau_a: FloatArray
    tau: FloatArray
    e_theta: FloatArray
    v: FloatArray
    omega: FloatArray
    estimator_reset: BoolArray  # (B,) the estimator diverged this tick and was restarted
    trusted: BoolArray  # (B,) the estimate may be acted on (else the robot holds)
    health: npt.NDArray[np.int64]  # (B,) bit set of HEALTH_* reasons (0: healthy)
    packed: FloatArray | None = None  # (B, kernels.N_OUT): the rows the fields above slice


@record
class EstimateInput:
    """What an estimator stage (Yang rounds or link state) hands the control step, batched.

    est: (B, 5) Yang state after this tick's round (held when no round ran; zeros for link
    state); lam_hat (B,); advanced (B,): a new estimate this tick (enters the settling window);
    agree (B,): the release test's neighbour condition; health (B,): HEALTH_* bits, where
    any bit makes the estimate untrusted and a released robot holds still.
    """

    est: FloatArray
    lam_hat: FloatArray
    advanced: BoolArray
    agree: BoolArray
    health: npt.NDArray[np.int64]
    settle: bool | BoolArray = True  # False: no settling window needed (link state; per agent)


@record
class FleetOutput:
    v: FloatArray  # (B,) [m/s]
    omega: FloatArray  # (B,) [rad/s]
    tau: FloatArray  # (B, 2) [m/s] single-integrator velocity, saturated, zero when holding
    state: AgentState
    diag: FleetDiagnostics


@record
class Diagnostics:
    """One agent's diagnostics of one tick (published on its diagnostics channel)."""

    lambda2_hat: float
    lambda2_used: float
    beta2: float
    n_neighbors: int
    released: bool
    pose_ok: bool
    tau_c: tuple[float, float]
    tau_f: tuple[float, float]
    tau_a: tuple[float, float]
    tau: tuple[float, float]
    e_theta: float
    v: float
    omega: float
    estimator_reset: bool
    trusted: bool = True
    health: int = 0


@record
class TickOutput:
    v: float  # [m/s]
    omega: float  # [rad/s]
    est: FloatArray  # (5,) estimator state to publish to peers
    state: AgentState
    diag: Diagnostics


def fleet_tick(
    own_pose: FloatArray,
    peer_xy: FloatArray,
    peer_est: FloatArray,
    peer_valid: BoolArray,
    params: TickParams,
    state: AgentState,
    lambda2_override: FloatArray | None = None,
    obstacle_xy: FloatArray | None = None,
    estimate: EstimateInput | None = None,
) -> FleetOutput:
    """One tick of B agents (IV.3, IV.14–IV.16, IV.18–IV.20 and the Yang et al. estimator).

    own_pose (B, 3) [m, m, rad]; peer_xy (B, M, 2) [m]; peer_est (B, M, 5); peer_valid (B, M)
    marks which peer slots hold data. Non-finite own poses stop the robot and freeze its
    estimator; non-finite peer data is ignored. lambda2_override (B,) replaces λ̂2 (oracle).
    obstacle_xy (B, K, 2): positions that only repel (IV.15), e.g. the last known place of a
    robot whose agent died; NaN rows are ignored. estimate: the output of an estimator stage
    (`yang_round` behind the round synchronizer, or the link-state view); without it the tick
    runs one Yang step on peer_est itself (the synchronous iteration).
    """
    return _fleet_output(_fleet_tick(
        own_pose, peer_xy, peer_est, peer_valid, params, state, lambda2_override, obstacle_xy,
        estimate,
    ))


def yang_round(
    est: FloatArray,
    own_xy: FloatArray,
    peer_xy: FloatArray,
    peer_est: FloatArray,
    peer_ok: BoolArray,
    params: TickParams,
    ticks: int = 1,
) -> FloatArray:
    """One round of the Yang et al. estimator for B agents (docs/maths.md §1.1), (B, 5).

    own_xy (B, 2) and peer_xy (B, M, 2) are the positions sent with the round's states, so two
    neighbours weigh their edge with the same ψ(d_ij) and the PI consensus keeps its sums.
    ticks: control periods the round integrates, neighbours held (estimator.round_ticks).
    """
    p = params
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        nb, a, c = _yang_weights(own_xy, peer_xy, peer_ok, p)
        pest = np.where(nb[..., None], peer_est, 0.0)
        return estimator_step(est, pest, a, c, p.gains, p.dt * ticks, p.substeps * ticks,
                              p.est_matrices)


def _yang_weights(
    own_xy: FloatArray, peer_xy: FloatArray, peer_ok: BoolArray, p: TickParams
) -> tuple[BoolArray, FloatArray, FloatArray]:
    """N_k (II.3) and the Yang weights a_kj = ψ(d_kj) (II.1), c_kj (docs/maths.md §1.6), (B, M).

    own_xy (B, 2), peer_xy (B, M, 2); call under np.errstate (the bump overflows by design).
    """
    rel = own_xy[:, None, :] - peer_xy
    d = np.sqrt((rel * rel).sum(-1))
    nb = peer_ok & (d < p.rho2)
    a = bump_value(d, p.rho1, p.rho2) * nb
    if p.consensus == "smooth":
        c = bump_value(d, p.consensus_rho1, p.rho2) * nb
    else:
        c = consensus_weights(d, p.rho1, p.rho2, p.consensus, p.consensus_rho1) * nb
    return nb, a, c


def _fleet_tick(
    own_pose: FloatArray,
    peer_xy: FloatArray,
    peer_est: FloatArray,
    peer_valid: BoolArray,
    p: TickParams,
    state: AgentState,
    lambda2_override: FloatArray | None,
    obstacle_xy: FloatArray | None,
    estimate: EstimateInput | None,
) -> _TickCore:
    if kernels.all_finite(own_pose, peer_xy, peer_est):  # the usual case
        own_ok = p.all_ok
        valid, own = peer_valid, own_pose
    else:
        own_ok = np.isfinite(own_pose.sum(-1))
        valid = peer_valid & np.isfinite(peer_xy.sum(-1) + peer_est.sum(-1))
        own = np.where(own_ok[:, None], own_pose, 0.0)
        peer_xy = np.where(valid[..., None], peer_xy, FAR)
        peer_est = np.where(valid[..., None], peer_est, 0.0)
    n_b = own.shape[0]

    # λ2 estimate: from an estimator stage, or one synchronous Yang step on peer_est here.
    nb = pest = None
    if estimate is None:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            nb, a, c = _yang_weights(own[:, :2], peer_xy, valid, p)
            pest = np.where(valid[..., None], peer_est, 0.0)
            est = estimator_step(state.est, pest, a, c, p.gains, p.dt, p.substeps,
                                 p.est_matrices)
        if not own_ok.all():
            est = np.where(own_ok[:, None], est, state.est)
        advanced = own_ok
        health = np.zeros(n_b, dtype=np.int64)
    else:
        est, health = estimate.est, estimate.health
        advanced = estimate.advanced if own_ok is p.all_ok else estimate.advanced & own_ok
    est_reset = p.no_reset
    if not kernels.all_finite(est, est, est):
        # A diverged estimator (e.g. far too much message delay, docs/maths.md §1.5) must not
        # leave the robot stuck: restart it from a non-zero state and hold until it re-settles.
        est_reset = ~np.all(np.isfinite(est), axis=-1)
        est = np.where(est_reset[:, None], p.est_restart, est)
        health = health | np.where(est_reset, HEALTH_RESET, 0)
        state = replace(
            state,
            released=state.released & ~est_reset,
            hist=np.where(est_reset[:, None], np.nan, state.hist),
        )
    if estimate is None or p.kind == "yang":
        lam_hat = lambda2_estimate(est, p.gains)
    else:
        lam_hat = estimate.lam_hat
    lam_used = lam_hat if lambda2_override is None else np.asarray(lambda2_override, float)

    ticks = state.ticks + 1
    if (bool(state.released[0]) if n_b == 1 else bool(state.released.all())):
        released, hist = state.released, state.hist
    else:
        with np.errstate(invalid="ignore"):
            released, hist = _release_test(
                p, state, ticks, lam_hat, pest, nb, own_ok, lambda2_override, estimate, advanced
            )
    trusted = health == 0 if lambda2_override is None else p.all_ok

    # Connectivity (IV.3a/b or IV.2 / Section III), avoidance (IV.15), formation (IV.14) and
    # the unicycle map (IV.18–IV.20): one compiled loop over the agents.
    decentralized = p.mode == "decentralized"
    if decentralized:
        tau_c_in, beta_in = p.no_tau_c, p.no_beta
    else:
        beta_in, tau_c_in = _centralized_terms(p, own, peer_xy, peer_est, valid)
    out = kernels.tick_terms(
        np.ascontiguousarray(own, dtype=np.float64),
        np.ascontiguousarray(peer_xy, dtype=np.float64),
        np.ascontiguousarray(valid, dtype=np.bool_),
        p.no_obstacles if obstacle_xy is None
        else np.ascontiguousarray(obstacle_xy, dtype=np.float64),
        np.ascontiguousarray(lam_used, dtype=np.float64),
        p.goals, p.fgain, released, own_ok, p.movable, trusted, tau_c_in, beta_in,
        decentralized, p.local_graph == "induced", *p.kernel_args, kernels.NO_LAW_CACHE,
    )
    new_state = AgentState(
        est=est, released=released, hist=hist, ticks=ticks, n_new=state.n_new + advanced
    )
    return _TickCore(out, new_state, lam_hat, lam_used, own_ok, est_reset, trusted, health)


@record
class _TickCore:
    """What _fleet_tick computes: the kernel's packed rows (B, kernels.N_OUT) and the rest."""

    out: FloatArray
    state: AgentState
    lam_hat: FloatArray
    lam_used: FloatArray
    own_ok: BoolArray
    est_reset: BoolArray
    trusted: BoolArray
    health: npt.NDArray[np.int64]


def _fleet_output(c: _TickCore) -> FleetOutput:
    diag = packed_diagnostics(c.out, c.lam_hat, c.lam_used, c.state.released, c.own_ok,
                              c.est_reset, c.trusted, c.health)
    return FleetOutput(
        v=diag.v, omega=diag.omega, tau=c.out[:, kernels.TAU_SAT : kernels.TAU_SAT + 2],
        state=c.state, diag=diag,
    )


def packed_diagnostics(
    out: FloatArray, lam_hat: FloatArray, lam_used: FloatArray, released: BoolArray,
    pose_ok: BoolArray, est_reset: BoolArray, trusted: BoolArray,
    health: npt.NDArray[np.int64],
) -> FleetDiagnostics:
    """FleetDiagnostics from kernels.tick_terms' packed rows out (…, N_OUT) and the rest, any
    leading shape (a tick's agents, or a compiled block's ticks × agents)."""
    return FleetDiagnostics(
        lambda2_hat=lam_hat,
        lambda2_used=lam_used,
        beta2=out[..., kernels.BETA2],
        n_neighbors=out[..., kernels.N_NB].astype(np.int64),
        released=released,
        pose_ok=pose_ok,
        tau_c=out[..., kernels.TAU_C : kernels.TAU_C + 2],
        tau_f=out[..., kernels.TAU_F : kernels.TAU_F + 2],
        tau_a=out[..., kernels.TAU_A : kernels.TAU_A + 2],
        tau=out[..., kernels.TAU : kernels.TAU + 2],
        e_theta=out[..., kernels.E_THETA],
        v=out[..., kernels.V],
        omega=out[..., kernels.OMEGA],
        estimator_reset=est_reset,
        trusted=trusted,
        health=health,
        packed=out,
    )


def _nearby_peers(
    own_xy: FloatArray, peer_xy: FloatArray, peer_est: FloatArray, valid: BoolArray, reach: float
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Keep, per agent and in id order, only valid peers closer than `reach` [m].

    Peers beyond max(ρ2, R) influence neither the estimator nor any term of τ_k, so dropping
    them early turns the O(N³) local-graph work of a large fleet into O(degree³). With every
    peer in reach (small fleets) the arrays pass through untouched.
    """
    if valid.shape[-1] <= COMPACT_ABOVE:
        return peer_xy, peer_est, valid
    delta = np.where(valid[..., None], peer_xy - own_xy[:, None, :], FAR)
    keep = valid & ((delta * delta).sum(-1) < reach * reach)
    m_max = int(keep.sum(-1).max()) if keep.size else 0
    if m_max == keep.shape[-1]:
        return peer_xy, peer_est, valid
    order = np.argsort(~keep, axis=-1, kind="stable")[:, :m_max]
    return (
        np.take_along_axis(peer_xy, order[..., None], axis=1),
        np.take_along_axis(peer_est, order[..., None], axis=1),
        np.take_along_axis(keep, order, axis=1),
    )


def _release_test(
    p: TickParams,
    state: AgentState,
    ticks: int,
    lam_hat: FloatArray,
    pest: FloatArray,
    nb: BoolArray,
    own_ok: BoolArray,
    lambda2_override: FloatArray | None,
    estimate: EstimateInput | None,
    advanced: BoolArray,
) -> tuple[BoolArray, FloatArray]:
    """Release once λ̂2 varied < tolerance over the window and agrees with the neighbours'.

    The window holds the last estimates that were new (one per Yang round), so a round
    stretched by message delay cannot pass for a settled one. An exact estimate (link state)
    needs no window: the hold time, a complete view and λ2 > 0 suffice.
    """
    hist = state.hist.copy()
    rows = np.arange(hist.shape[0])
    slot = state.n_new % p.window_ticks
    hist[rows, slot] = np.where(advanced, lam_hat, hist[rows, slot])
    if lambda2_override is not None or p.mode != "decentralized":
        # The law does not use λ̂2 (oracle, IV.2, Section III): only the hold time applies.
        ready = np.full(lam_hat.shape, ticks >= p.hold_ticks)
    else:
        if estimate is not None and not np.any(estimate.settle):
            settled = np.ones(lam_hat.shape, dtype=bool)
        else:
            spread = np.max(hist, axis=-1) - np.min(hist, axis=-1)  # NaN until window is full
            settled = spread <= p.tolerance * np.abs(lam_hat)
            if estimate is not None:  # per agent: a Yang estimate vouched for (exchange.py)
                settled |= ~np.asarray(estimate.settle, dtype=bool)
        if estimate is None:
            nb_lam = lambda2_estimate(pest, p.gains)
            tol = p.neighbor_tolerance * np.abs(lam_hat)[:, None]
            gap = np.abs(nb_lam - lam_hat[:, None]) <= tol
            agree = np.all(gap | ~nb, axis=-1)
        else:
            agree = estimate.agree
        ready = (ticks >= p.hold_ticks) & settled & agree & (lam_hat > 0.0)
    return state.released | (ready & own_ok), hist


def _centralized_terms(
    p: TickParams, own: FloatArray, peer_xy: FloatArray, peer_est: FloatArray, valid: BoolArray
) -> tuple[FloatArray, FloatArray]:
    """IV.2 (β(det M) with det M thresholds) or Section III (always ascend log det M)."""
    peer_xy, _, valid = _nearby_peers(own[:, :2], peer_xy, peer_est, valid, max(p.rho2, p.R))
    n_b = own.shape[0]
    beta = np.zeros(n_b)
    tau_c = np.zeros((n_b, 2))
    for b in range(n_b):
        g_b, det_m = global_logdet_gradient(
            own[b, :2], peer_xy[b][valid[b]], p.rho1, p.rho2, weight_floor=p.weight_floor
        )
        beta[b] = -1.0 if p.mode == "logdet" else det_gain(det_m, p.alpha_bar_det, p.alpha_lower)
        tau_c[b] = -p.k_c * beta[b] * g_b
    return beta, tau_c


@cache
def _all_valid(m: int) -> BoolArray:
    """(1, m) True, read-only: agent_tick's peer mask (it is given only the peers it heard).

    Memoized because a fresh np.ones costs ~2 µs of a single agent's tick; a pure function
    of m, so TickParams stays immutable. m is bounded by the fleet size.
    """
    valid = np.ones((1, m), dtype=bool)
    valid.flags.writeable = False
    return valid


def agent_tick(
    own_pose: npt.ArrayLike,
    peer_ids: npt.ArrayLike,
    peer_xy: npt.ArrayLike,
    peer_est: npt.ArrayLike,
    params: TickParams,
    state: AgentState,
    lambda2_override: float | None = None,
    obstacle_xy: npt.ArrayLike | None = None,
    estimate: EstimateInput | None = None,
) -> TickOutput:
    """One tick of one agent (B = 1): what `fiedler agent` calls on every mocap frame.

    own_pose (3,) [m, m, rad]; peer_ids (m,) ascending; peer_xy (m, 2); peer_est (m, 5): each
    peer's last published position and estimator state. Returns (v, ω), the estimator state to
    publish, the new AgentState and Diagnostics. obstacle_xy (K, 2): last known positions of
    robots whose data is gone (left or stale); they only repel.
    """
    n_ids = len(peer_ids)
    xy = np.asarray(peer_xy, dtype=float).reshape(1, -1, 2)
    est = np.asarray(peer_est, dtype=float).reshape(1, -1, 5)
    m = xy.shape[1]
    if n_ids != m or n_ids != est.shape[1]:
        raise ValueError(f"peer arrays disagree: {n_ids} ids, {m} xy, {est.shape[1]} est")
    valid = _all_valid(m)
    override = None if lambda2_override is None else np.array([lambda2_override], float)
    c = _fleet_tick(
        np.asarray(own_pose, dtype=float).reshape(1, 3),
        xy,
        est,
        valid,
        params,
        state,
        override,
        None if obstacle_xy is None else np.asarray(obstacle_xy, dtype=float).reshape(1, -1, 2),
        estimate,
    )
    # Row 0 straight into Diagnostics: the values FleetDiagnostics would hold, without
    # slicing a dozen (1, k) views a single agent never reads (a third of its tick).
    r = c.out[0].tolist()
    K = kernels
    diag = Diagnostics(
        lambda2_hat=float(c.lam_hat[0]),
        lambda2_used=float(c.lam_used[0]),
        beta2=r[K.BETA2],
        n_neighbors=int(r[K.N_NB]),
        released=bool(c.state.released[0]),
        pose_ok=bool(c.own_ok[0]),
        tau_c=(r[K.TAU_C], r[K.TAU_C + 1]),
        tau_f=(r[K.TAU_F], r[K.TAU_F + 1]),
        tau_a=(r[K.TAU_A], r[K.TAU_A + 1]),
        tau=(r[K.TAU], r[K.TAU + 1]),
        e_theta=r[K.E_THETA],
        v=r[K.V],
        omega=r[K.OMEGA],
        estimator_reset=bool(c.est_reset[0]),
        trusted=bool(c.trusted[0]),
        health=int(c.health[0]),
    )
    return TickOutput(v=diag.v, omega=diag.omega, est=c.state.est[0].copy(), state=c.state,
                      diag=diag)
