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

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.core.graph import bump, det_reduced_laplacian, laplacian, pairwise_distances
from fiedler.agent.core.tick import (
    AgentState,
    FleetOutput,
    TickParams,
    agent_diagnostics,
    agent_tick,
    fleet_tick,
    initial_agent_state,
)
from fiedler.agent.core.unicycle import integrate_unicycle, limit_wheel_speeds

FloatArray = npt.NDArray[np.float64]

MOCAP_STREAM = 1  # rng stream ids: [seed, stream] keeps noise and loss independent
LOSS_STREAM = 2


class SimLog(Protocol):
    """What the simulator writes to (agent.recording.LogWriter satisfies it)."""

    def pose(
        self, t: float, robot_id: int, x: float, y: float, theta: float, *, truth: bool = False
    ) -> None: ...
    def estimator(
        self, t: float, robot_id: int, est: list[float], lambda2_hat: float, released: bool
    ) -> None: ...
    def command(self, t: float, robot_id: int, v: float, omega: float) -> None: ...
    def diagnostics(self, t: float, robot_id: int, diag: dict) -> None: ...
    def fleet(
        self, t: float, lambda2: float, det_m: float, d_min: float, d_min_pair: tuple[int, int]
    ) -> None: ...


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
    dist = pairwise_distances(xy)
    n = xy.shape[0]
    w = bump(dist, rho1, rho2)
    np.einsum("ii->i", w)[...] = 0.0
    lap = laplacian(w)
    eig = np.linalg.eigvalsh(lap)
    np.einsum("ii->i", dist)[...] = np.inf
    flat = int(np.argmin(dist))
    i, j = divmod(flat, n)
    return FleetMetrics(
        lambda2=float(eig[1]),
        det_m=det_reduced_laplacian(lap) if with_det else float("nan"),
        d_min=float(dist[i, j]),
        d_min_pair=(ids[min(i, j)], ids[max(i, j)]),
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
    agent_params: list[TickParams] = []
    if engine == "per-agent":
        agent_params = [TickParams.from_config(cfg, rid) for rid in ids]
        if p.v_sign != 1.0:
            agent_params = [ap.with_printed_iv20_sign() for ap in agent_params]
    agent_states = [initial_agent_state(ap, cfg.seed) for ap in agent_params]
    steps = cfg.n_ticks if n_ticks is None else n_ticks
    dt = cfg.dt
    wheel_base = np.array([cfg.robot(rid).wheel_base for rid in ids])
    wheel_max = cfg.limits.wheel_speed_max
    rho1, rho2 = cfg.control.rho1, cfg.control.rho2

    rng_mocap = np.random.default_rng([cfg.seed, MOCAP_STREAM])
    rng_loss = np.random.default_rng([cfg.seed, LOSS_STREAM])
    x = np.array([[r.start.x, r.start.y, r.start.theta] for r in cfg.robots], dtype=float)
    others = _peer_tables(n)
    rows = np.arange(n)[:, None]
    rx_xy = np.zeros((n, n, 2))
    rx_est = np.zeros((n, n, 5))
    rx_valid = np.zeros((n, n), dtype=bool)
    published: deque[tuple[FloatArray, FloatArray]] = deque(maxlen=sim.delay_ticks + 1)

    t_arr = np.arange(steps) * dt
    pose_hist = np.empty((steps, n, 3))
    lam_true = np.full(steps, np.nan)
    dmin_hist = np.full(steps, np.nan)
    lam_hat_hist = np.empty((steps, n))
    rel_hist = np.empty((steps, n), dtype=bool)
    cmd_hist = np.empty((steps, n, 2))
    metrics = fleet_metrics(x[:, :2], ids, rho1, rho2)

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

        if engine == "batched":
            peer_xy = rx_xy[rows, others]
            peer_est = rx_est[rows, others]
            peer_valid = rx_valid[rows, others]
            out: FleetOutput = fleet_tick(
                measured, peer_xy, peer_est, peer_valid, p, state, override
            )
            state = out.state
            v, omega, tau, est = out.v, out.omega, out.tau, out.state.est
            lam_hat, released = out.diag.lambda2_hat, out.diag.released
            diags = [agent_diagnostics(out.diag, k) for k in range(n)] if log is not None else []
        else:
            v, omega = np.zeros(n), np.zeros(n)
            tau, est = np.zeros((n, 2)), np.zeros((n, 5))
            lam_hat, released = np.zeros(n), np.zeros(n, dtype=bool)
            diags = []
            for k in range(n):
                peers = others[k][rx_valid[k, others[k]]]
                o = agent_tick(
                    measured[k],
                    np.asarray([ids[j] for j in peers]),
                    rx_xy[k, peers],
                    rx_est[k, peers],
                    agent_params[k],
                    agent_states[k],
                    None if override is None else float(override[k]),
                )
                agent_states[k] = o.state
                v[k], omega[k], est[k] = o.v, o.omega, o.est
                lam_hat[k], released[k] = o.diag.lambda2_hat, o.diag.released
                tau[k] = o.diag.tau if o.diag.released else (0.0, 0.0)
                diags.append(o.diag)

        lam_hat_hist[step], rel_hist[step] = lam_hat, released
        cmd_hist[step, :, 0], cmd_hist[step, :, 1] = v, omega
        if log is not None and step % sim.log_every == 0:
            _log_tick(log, t, ids, x, measured, est, lam_hat, released, v, omega, diags, metrics)

        # Messages published after this tick reach peers at the next one (plus the delay).
        published.append((measured[:, :2].copy(), est.copy()))
        if len(published) == published.maxlen:
            msg_xy, msg_est = published[0]
            deliver = ~np.eye(n, dtype=bool)
            if sim.loss_probability > 0.0:
                deliver &= rng_loss.random((n, n)) >= sim.loss_probability
            rx_xy[deliver] = np.broadcast_to(msg_xy, (n, n, 2))[deliver]
            rx_est[deliver] = np.broadcast_to(msg_est, (n, n, 5))[deliver]
            rx_valid |= deliver

        x = _step_world(cfg, x, v, omega, tau, wheel_base, wheel_max, dt)
        if progress is not None:
            progress(step + 1, steps)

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
        final_pose=x,
    )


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
    new = x.copy()
    if cfg.sim.dynamics == "single_integrator":
        new[:, :2] += tau * dt
        moving = np.hypot(tau[:, 0], tau[:, 1]) > 0
        new[moving, 2] = np.arctan2(tau[moving, 1], tau[moving, 0])
        return new
    # The loopback bridge runs these very functions: a lockstep run stays bit-identical.
    for k in range(x.shape[0]):
        vk, wk = limit_wheel_speeds(float(v[k]), float(omega[k]), float(wheel_base[k]), wheel_max)
        new[k] = integrate_unicycle(float(x[k, 0]), float(x[k, 1]), float(x[k, 2]), vk, wk, dt)
    return new


def _log_tick(
    log: SimLog,
    t: float,
    ids: list[int],
    x: FloatArray,
    measured: FloatArray,
    est: FloatArray,
    lam_hat: FloatArray,
    released: npt.NDArray[np.bool_],
    v: FloatArray,
    omega: FloatArray,
    diags: list,
    metrics: FleetMetrics,
) -> None:
    for k, rid in enumerate(ids):
        log.pose(t, rid, float(measured[k, 0]), float(measured[k, 1]), float(measured[k, 2]))
        log.pose(t, rid, float(x[k, 0]), float(x[k, 1]), float(x[k, 2]), truth=True)
        log.estimator(t, rid, [float(e) for e in est[k]], float(lam_hat[k]), bool(released[k]))
        log.command(t, rid, float(v[k]), float(omega[k]))
        if diags:
            d = diags[k]  # its fields as a dict, shallow (asdict deep-copied every tuple)
            log.diagnostics(t, rid, {f.name: getattr(d, f.name) for f in fields(d)})
    log.fleet(t, metrics.lambda2, metrics.det_m, metrics.d_min, metrics.d_min_pair)
