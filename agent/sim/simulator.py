"""Reference simulator: N robots in one process, each running the per-agent tick.

Every robot sees only what it would receive: its own (noisy) mocap pose of this frame and, from
each peer, the position and estimator state that peer published after its previous tick
(optionally delayed by `delay_ticks` and lost with `loss_probability`, the last received message
being kept). Timing follows docs/architecture.md: frame n → ticks → commands → the world
integrates one step dt with the Create's wheel limits → frame n + 1. Deterministic for a seed.

Two engines run the same `fleet_tick`: "batched" evaluates the whole fleet in one call (fast);
"per-agent" calls `agent_tick` robot by robot with only the peers it heard from, which is
exactly what `fiedler agent` does, so the distributed lockstep run can be compared bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.core import kernels
from fiedler.agent.core.exchange import LAMBDA2_SPLIT, AgentEstimator, PeerMessage, StageSettings
from fiedler.agent.core.linkstate import (
    UNKNOWN,
    LinkView,
    empty_views,
)
from fiedler.agent.core.tick import (
    HEALTH_DISCONNECTED,
    HEALTH_INCOMPLETE,
    AgentState,
    Diagnostics,
    EstimateInput,
    FleetDiagnostics,
    FleetOutput,
    TickParams,
    agent_tick,
    fleet_tick,
    health_event,
    initial_agent_state,
)
from fiedler.agent.log.writer import TickBlock

FloatArray = npt.NDArray[np.float64]

MOCAP_STREAM = 1  # rng stream ids: [seed, stream] keeps noise and loss independent
LOSS_STREAM = 2


class SimLog(Protocol):
    """What the simulator writes to (agent.log.writer.LogWriter satisfies it)."""

    def ticks(self, block: TickBlock) -> None: ...
    def event(self, t: float, kind: str, message: str, robot_id: int | None = None) -> None: ...


@dataclass(frozen=True)
class FleetMetrics:
    """Connectivity and separation of a whole configuration (analysis only)."""

    lambda2: float
    det_m: float
    d_min: float
    d_min_pair: tuple[int, int]


def fleet_metrics(
    xy: FloatArray, ids: list[int], rho1: float, rho2: float, *, with_det: bool = True
) -> FleetMetrics:
    """True λ2, det M (NaN unless with_det) and the closest pair of xy (N, 2) [m]."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    n = xy.shape[0]
    lam2 = float(kernels.view_lambda2(xy[None], np.ones((1, n), dtype=np.bool_), rho1, rho2)[0])
    det_m = kernels.det_m(xy, rho1, rho2) if with_det else float("nan")
    d_min, i, j = kernels.min_distance(xy)
    return FleetMetrics(
        lambda2=lam2,
        det_m=det_m,
        d_min=float(d_min),
        d_min_pair=(ids[i], ids[j]),
    )


@dataclass
class SimResult:
    """Time series of a simulated experiment; index n is frame n, t = n·dt [s]."""

    config: ExperimentConfig
    ids: list[int]
    t: FloatArray  # (T,)
    pose: FloatArray  # (T, N, 3) true poses [m, m, rad]
    lambda2: FloatArray  # (T,) true λ2 from the true poses
    d_min: FloatArray  # (T,) closest pair distance [m]
    lambda2_hat: FloatArray  # (T, N) each robot's estimate after its tick
    released: npt.NDArray[np.bool_]  # (T, N)
    command: FloatArray  # (T, N, 2) (v, ω) sent
    health: npt.NDArray[np.int64]  # (T, N) estimate health bits (agent.core.tick.HEALTH_*)
    final_pose: FloatArray  # (N, 3) after the last step

    def index(self, robot_id: int) -> int:
        return self.ids.index(robot_id)

    def formation_errors(self) -> dict[int, float]:
        """Final distance of every robot with a goal to its goal [m]."""
        out = {}
        for k, rid in enumerate(self.ids):
            goal = self.config.robot(rid).goal
            if goal is not None:
                out[rid] = float(np.hypot(*(self.final_pose[k, :2] - np.asarray(goal))))
        return out

    def displacement(self, robot_id: int) -> FloatArray:
        """Distance of a robot from its start over time [m]."""
        k = self.index(robot_id)
        return np.hypot(*(self.pose[:, k, :2] - self.pose[0, k, :2]).T)


def _peer_tables(n: int) -> npt.NDArray[np.intp]:
    """(N, N−1) indices: row k lists every robot but k, in id order."""
    idx = np.arange(n)
    return np.array([np.delete(idx, k) for k in range(n)], dtype=np.intp).reshape(n, n - 1)


def simulate(
    cfg: ExperimentConfig,
    *,
    params: TickParams | None = None,
    log: SimLog | None = None,
    engine: Literal["batched", "per-agent"] = "batched",
    progress: Callable[[int, int], None] | None = None,
    fleet_every: int = 1,
    n_ticks: int | None = None,
) -> SimResult:
    """Run the experiment `cfg` for cfg.duration_s (or n_ticks) and return its time series.

    params overrides the tick parameters (e.g. TickParams.for_fleet(cfg).with_printed_iv20_sign()
    for the negative test). fleet_every computes the true λ2 every that many ticks (large N).
    """
    sim = cfg.sim
    ids = cfg.robot_ids
    n = len(ids)
    p = params if params is not None else TickParams.for_fleet(cfg)
    state: AgentState = initial_agent_state(p, cfg.seed)
    settings = StageSettings.from_config(cfg)
    agent_params = [p.agent(k) for k in range(n)]
    agent_states = [initial_agent_state(ap, cfg.seed) for ap in agent_params]
    # The estimator stage: per agent (the agent process's class), or the fleet's link-state
    # views at once, which is the same arithmetic (tests/test_exchange.py compares them).
    vectorized = engine == "batched" and p.kind == "linkstate"
    stages = [] if vectorized else [
        AgentEstimator(agent_params[k], ids, settings, agent_states[k].est) for k in range(n)
    ]
    steps = cfg.n_ticks if n_ticks is None else n_ticks
    dt = cfg.dt
    wheel_base = np.array([cfg.robot(rid).wheel_base for rid in ids])
    wheel_max = cfg.limits.wheel_speed_max
    rho1, rho2 = cfg.control.rho1, cfg.control.rho2
    reach = max(p.rho2, p.R) + settings.margin

    rng_mocap = np.random.default_rng([cfg.seed, MOCAP_STREAM])
    rng_loss = np.random.default_rng([cfg.seed, LOSS_STREAM])
    x = np.array([[r.start.x, r.start.y, r.start.theta] for r in cfg.robots], dtype=float)
    others = _peer_tables(n)
    rows = np.arange(n)[:, None]
    # What each agent last received from each peer (for the control law): position, frame.
    rx_xy = np.zeros((n, n, 2))
    rx_frame = np.full((n, n), -1, dtype=np.int64)
    views = empty_views(n, n)
    own_idx = np.arange(n)
    # Messages in flight: a ring of what was published at each of the last `depth` ticks, and
    # the tick at which each (receiver, sender) copy arrives (−1: lost or not sent).
    depth = 2 + sim.delay_ticks + sim.jitter_ticks
    ring_pos = np.zeros((depth, n, 2))
    ring_pos_tick = np.full(depth, -1, dtype=np.int64)
    ring_vxy = np.zeros((depth, n, n, 2))  # the link-state views sent at those ticks
    ring_vstamp = np.full((depth, n, n), UNKNOWN, dtype=np.int64)
    ring_msgs: list[list[PeerMessage]] = [[] for _ in range(depth)]
    arrive = np.full((depth, n, n), -1, dtype=np.int64)
    lat_base = np.full((n, n), 1 + sim.delay_ticks, dtype=np.int64)
    max_age = max(1, round(cfg.runtime.neighbor_max_age_s * cfg.rate_hz))

    t_arr = np.arange(steps) * dt
    pose_hist = np.empty((steps, n, 3))
    lam_true = np.full(steps, np.nan)
    dmin_hist = np.full(steps, np.nan)
    lam_hat_hist = np.empty((steps, n))
    rel_hist = np.empty((steps, n), dtype=bool)
    cmd_hist = np.empty((steps, n, 2))
    health_hist = np.zeros((steps, n), dtype=np.int64)
    metrics = fleet_metrics(x[:, :2], ids, rho1, rho2, with_det=log is not None)
    alive = [frozenset(ids) - {rid} for rid in ids]
    logged = None if log is None else _LogBuffer(log, ids, -(-steps // sim.log_every))

    for step in range(steps):
        t = step * dt
        pose_hist[step] = x
        if step % fleet_every == 0:
            metrics = fleet_metrics(x[:, :2], ids, rho1, rho2, with_det=log is not None)
            lam_true[step], dmin_hist[step] = metrics.lambda2, metrics.d_min
        measured = x.copy()
        if sim.pose_noise_m > 0.0:
            measured[:, :2] += rng_mocap.normal(0.0, sim.pose_noise_m, (n, 2))
        if sim.pose_noise_rad > 0.0:
            measured[:, 2] += rng_mocap.normal(0.0, sim.pose_noise_rad, n)
        override = np.full(n, metrics.lambda2) if sim.oracle else None

        # Deliver what arrives now, oldest publication first. A copy is used only from a
        # sender within reach (its own position in the message): the same rule as receive().
        if not vectorized:  # receive() applies the reach rule (and notes who is far)
            for slot in sorted(range(depth), key=lambda sl: int(ring_pos_tick[sl])):
                for i, j in zip(*np.nonzero(arrive[slot] == step), strict=True):
                    stages[i].receive(ring_msgs[slot][j], (measured[i, 0], measured[i, 1]))
        kernels.deliver(step, arrive, ring_pos_tick, ring_pos, measured, reach * reach, rx_xy,
                        rx_frame, vectorized, views.xy, views.stamp, ring_vxy, ring_vstamp)

        fresh = (rx_frame >= 0) & (step - 1 - rx_frame < max_age)
        peer_xy = rx_xy[rows, others]
        peer_valid = fresh[rows, others]
        if vectorized:
            views.xy[own_idx, own_idx] = measured[:, :2]  # linkstate.with_own_pose, in place
            views.stamp[own_idx, own_idx] = step
            estimate = _linkstate_estimates(views, step, settings, p, state.released)
        else:
            parts = [
                stages[k].step(step, (float(measured[k, 0]), float(measured[k, 1])), alive[k],
                               bool(state.released[k] if engine == "batched"
                                    else agent_states[k].released[0]))
                for k in range(n)
            ]
            estimate = _stack_estimates(parts)

        if engine == "batched":
            out: FleetOutput = fleet_tick(
                measured, peer_xy, np.zeros((*peer_xy.shape[:2], 5)), peer_valid, p, state,
                override, estimate=estimate,
            )
            state = out.state
            v, omega, tau, est = out.v, out.omega, out.tau, out.state.est
            lam_hat, released = out.diag.lambda2_hat, out.diag.released
            health_hist[step] = out.diag.health
            diags = out.diag
        else:
            v, omega = np.zeros(n), np.zeros(n)
            tau, est = np.zeros((n, 2)), np.zeros((n, 5))
            lam_hat, released = np.zeros(n), np.zeros(n, dtype=bool)
            diags = []
            for k in range(n):
                peers = others[k][fresh[k, others[k]]]
                o = agent_tick(
                    measured[k],
                    np.asarray([ids[j] for j in peers]),
                    rx_xy[k, peers],
                    np.zeros((len(peers), 5)),
                    agent_params[k],
                    agent_states[k],
                    None if override is None else float(override[k]),
                    estimate=_row(estimate, k),
                )
                agent_states[k] = o.state
                v[k], omega[k], est[k] = o.v, o.omega, o.est
                lam_hat[k], released[k] = o.diag.lambda2_hat, o.diag.released
                health_hist[step, k] = o.diag.health
                tau[k] = o.diag.tau if o.diag.released and o.diag.trusted else (0.0, 0.0)
                diags.append(o.diag)
        for k, stage in enumerate(stages):
            stage.adopt(est[k])

        lam_hat_hist[step], rel_hist[step] = lam_hat, released
        cmd_hist[step, :, 0], cmd_hist[step, :, 1] = v, omega
        if logged is not None:
            if step % sim.log_every == 0:
                logged.add(t, x, measured, est, lam_hat, released, v, omega,
                           _diag_columns(diags), metrics)
            prev = health_hist[step - 1] if step > 0 else np.zeros(n, dtype=np.int64)
            for k in np.flatnonzero(health_hist[step] != prev):
                msg = health_event(int(prev[k]), int(health_hist[step, k]))
                if msg is not None:
                    logged.flush()  # the file stays in time order
                    log.event(t, "estimate", msg, ids[k])

        # Publish: each copy to each peer arrives 1 + delay (+ jitter) ticks later, or is lost.
        slot = step % depth
        ring_pos[slot] = measured[:, :2]
        ring_pos_tick[slot] = step
        if vectorized:
            ring_vxy[slot] = views.xy  # what was sent
            ring_vstamp[slot] = views.stamp
        else:
            ring_msgs[slot] = [
                stages[k].message(step, (float(measured[k, 0]), float(measured[k, 1])),
                                  float(lam_hat[k]), bool(released[k]))
                for k in range(n)
            ]
        due = arrive[slot]
        np.add(lat_base, step, out=due)
        if sim.jitter_ticks > 0:
            due += rng_loss.integers(0, sim.jitter_ticks + 1, (n, n))
        due[own_idx, own_idx] = -1  # nobody receives its own copy
        if sim.loss_probability > 0.0:
            due[rng_loss.random((n, n)) < sim.loss_probability] = -1

        x = _step_world(cfg, x, v, omega, tau, wheel_base, wheel_max, dt)
        if progress is not None:
            progress(step + 1, steps)
    if logged is not None:
        logged.flush()

    return SimResult(
        config=cfg,
        ids=ids,
        t=t_arr,
        pose=pose_hist,
        lambda2=lam_true,
        d_min=dmin_hist,
        lambda2_hat=lam_hat_hist,
        released=rel_hist,
        command=cmd_hist,
        health=health_hist,
        final_pose=x,
    )


def _linkstate_estimates(views: LinkView, frame: int, settings: StageSettings, p: TickParams,
                         released: npt.NDArray[np.bool_]) -> EstimateInput:
    """`AgentEstimator.step` of kind linkstate for the whole fleet at once (one kernel)."""
    lam, complete, health = kernels.linkstate_estimate(
        views.xy, views.stamp, frame, settings.max_age_frames, p.rho1, p.rho2,
        np.ascontiguousarray(released, dtype=np.bool_), LAMBDA2_SPLIT, HEALTH_INCOMPLETE,
        HEALTH_DISCONNECTED)
    n = lam.shape[0]
    return EstimateInput(est=np.zeros((n, 5)), lam_hat=lam, advanced=np.ones(n, bool),
                         agree=complete, health=health, settle=False)


def _stack_estimates(parts: list[EstimateInput]) -> EstimateInput:
    return EstimateInput(
        est=np.concatenate([e.est for e in parts]),
        lam_hat=np.concatenate([e.lam_hat for e in parts]),
        advanced=np.concatenate([e.advanced for e in parts]),
        agree=np.concatenate([e.agree for e in parts]),
        health=np.concatenate([e.health for e in parts]),
        settle=parts[0].settle,
    )


def _row(e: EstimateInput, k: int) -> EstimateInput:
    return EstimateInput(e.est[k:k + 1], e.lam_hat[k:k + 1], e.advanced[k:k + 1],
                         e.agree[k:k + 1], e.health[k:k + 1], e.settle)


def _step_world(
    cfg: ExperimentConfig,
    x: FloatArray,
    v: FloatArray,
    omega: FloatArray,
    tau: FloatArray,
    wheel_base: FloatArray,
    wheel_max: float,
    dt: float,
) -> FloatArray:
    """Advance the true poses one step: unicycles under the Create's wheel limit, or IV.1."""
    if cfg.sim.dynamics == "single_integrator":
        new = x.copy()
        new[:, :2] += tau * dt
        moving = np.hypot(tau[:, 0], tau[:, 1]) > 0
        new[moving, 2] = np.arctan2(tau[moving, 1], tau[moving, 0])
        return new
    # The loopback bridge runs unicycle.limit_wheel_speeds and integrate_unicycle; this is
    # their arithmetic compiled (tests/test_kernels.py), so a lockstep run stays equal.
    return kernels.step_unicycles(x, np.ascontiguousarray(v, dtype=np.float64),
                                  np.ascontiguousarray(omega, dtype=np.float64), wheel_base,
                                  float(wheel_max), float(dt))


LOG_BLOCK_TICKS = 100  # logged ticks encoded per LogWriter.ticks call


class _LogBuffer:
    """The logged ticks of the fleet, kept in arrays and written a block at a time."""

    def __init__(self, log: SimLog, ids: list[int], n_logged: int) -> None:
        self.log, self.ids = log, ids
        b, n = max(1, min(LOG_BLOCK_TICKS, n_logged)), len(ids)
        self.size, self.used = b, 0
        self.t = np.zeros(b)
        self.pose, self.true_pose = np.zeros((b, n, 3)), np.zeros((b, n, 3))
        self.est = np.zeros((b, n, 5))
        self.lam_hat, self.released = np.zeros((b, n)), np.zeros((b, n), dtype=bool)
        self.v, self.omega = np.zeros((b, n)), np.zeros((b, n))
        self.fleet = np.zeros((b, 3))  # λ2, det M, d_min
        self.pair = np.zeros((b, 2), dtype=np.int64)
        self.diag: dict[str, npt.NDArray] = {}

    def add(self, t: float, x: FloatArray, measured: FloatArray, est: FloatArray,
            lam_hat: FloatArray, released: npt.NDArray[np.bool_], v: FloatArray,
            omega: FloatArray, diag: dict[str, npt.NDArray], metrics: FleetMetrics) -> None:
        i = self.used
        self.t[i] = t
        self.pose[i], self.true_pose[i], self.est[i] = measured, x, est
        self.lam_hat[i], self.released[i], self.v[i], self.omega[i] = lam_hat, released, v, omega
        self.fleet[i] = metrics.lambda2, metrics.det_m, metrics.d_min
        self.pair[i] = metrics.d_min_pair
        for name, col in diag.items():
            if name not in self.diag:
                self.diag[name] = np.zeros((self.size, *np.shape(col)), dtype=np.asarray(col).dtype)
            self.diag[name][i] = col
        self.used = i + 1
        if self.used == self.size:
            self.flush()

    def flush(self) -> None:
        u = self.used
        if u == 0:
            return
        self.log.ticks(TickBlock(
            t=self.t[:u], ids=self.ids, pose=self.pose[:u], true_pose=self.true_pose[:u],
            est=self.est[:u], lambda2_hat=self.lam_hat[:u], released=self.released[:u],
            v=self.v[:u], omega=self.omega[:u],
            diagnostics={k: a[:u] for k, a in self.diag.items()},
            lambda2=self.fleet[:u, 0], det_m=self.fleet[:u, 1], d_min=self.fleet[:u, 2],
            d_min_pair=self.pair[:u]))
        self.used = 0


_DIAG_FIELDS = tuple(f.name for f in fields(Diagnostics))  # the order of a message's keys


def _diag_columns(diag: FleetDiagnostics | list[Diagnostics]) -> dict[str, npt.NDArray]:
    """The per-robot diagnostics of one tick as columns, in `Diagnostics` field order."""
    if isinstance(diag, list):
        return {name: np.array([getattr(d, name) for d in diag]) for name in _DIAG_FIELDS}
    return {name: getattr(diag, name) for name in _DIAG_FIELDS}
