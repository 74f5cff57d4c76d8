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
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from fiedler.agent.config import ExperimentConfig, parse_config
from fiedler.agent.core import kernels
from fiedler.agent.core.exchange import LAMBDA2_SPLIT, AgentEstimator, PeerMessage, StageSettings
from fiedler.agent.core.linkstate import (
    LAMBDA2_TOL,
    TRACK_FROM,
    TRACK_ITERS,
    UNKNOWN,
    Lambda2Tracker,
    LinkView,
    empty_views,
    stage_estimate,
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
    initial_agent_state,
)
from fiedler.agent.log.writer import TickBlock
from fiedler.agent.params import fleet_params, stage_settings
from fiedler.agent.sim import kernels as sim_kernels
from fiedler.agent.sim.log_buffer import LogBuffer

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
    xy: FloatArray, ids: list[int], rho1: float, rho2: float, *, with_det: bool = True,
    lambda2: float | None = None,
) -> FleetMetrics:
    """True λ2 (unless given), det M (NaN unless with_det) and the closest pair of xy (N, 2)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    n = xy.shape[0]
    lam2 = (float(kernels.view_lambda2(xy[None], np.ones((1, n), dtype=np.bool_), rho1, rho2)[0])
            if lambda2 is None else lambda2)
    det_m = sim_kernels.det_m(xy, rho1, rho2) if with_det else float("nan")
    d_min, i, j = sim_kernels.min_distance(xy)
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
    compiled: bool = True,
) -> SimResult:
    """Run the experiment `cfg` for cfg.duration_s (or n_ticks) and return its time series.

    params overrides the tick parameters (e.g. fleet_params(cfg).with_printed_iv20_sign() for
    the negative test). fleet_every computes the true λ2 every that many ticks (large N).
    compiled: once a batched link-state fleet is released, run its ticks in compiled blocks
    (sim.kernels.released_block, the same arithmetic); False keeps every tick in Python.
    """
    sim, ids = cfg.sim, cfg.robot_ids
    n = len(ids)
    p = params if params is not None else fleet_params(cfg)
    agents = _Agents.start(cfg, p, stage_settings(cfg), engine)
    steps = cfg.n_ticks if n_ticks is None else n_ticks
    world = _World.start(cfg)
    wire = _Wire.empty(n, sim.delay_ticks, sim.jitter_ticks)
    reach = max(p.rho2, p.R) + agents.settings.margin
    max_age = max(1, round(cfg.runtime.neighbor_max_age_s * cfg.rate_hz))
    rng_mocap = np.random.default_rng([cfg.seed, MOCAP_STREAM])
    rng_loss = np.random.default_rng([cfg.seed, LOSS_STREAM])
    series = _Series.empty(steps, n)
    with_det = log is not None
    metrics = None
    logged = None if log is None else LogBuffer(log, ids, -(-steps // sim.log_every))

    block = (_ReleasedBlock.start(cfg, p, agents, reach, max_age, with_det, fleet_every)
             if compiled else None)
    step = 0
    while step < steps:
        if block is not None and block.ready(agents, world):
            step, metrics = block.run(step, steps, world, wire, agents, series, logged, metrics,
                                      rng_mocap, rng_loss)
            if progress is not None:
                progress(step, steps)
            continue
        t = step * cfg.dt
        series.pose[step] = world.x
        measured = _measure(world.x, sim.pose_noise_m, sim.pose_noise_rad, rng_mocap)
        _deliver(wire, step, measured, agents, reach)
        fresh = (wire.rx_frame >= 0) & (step - 1 - wire.rx_frame < max_age)
        truth = world.x[:, :2] if step % fleet_every == 0 else None
        estimate = _estimate(agents, step, measured)
        lam_true = None
        if agents.truth is not None and (truth is not None or metrics is None):
            lam_true = float(agents.truth(world.x[None, :, :2], np.ones((1, n), bool))[0])
        if truth is not None or metrics is None:
            metrics = fleet_metrics(world.x[:, :2], ids, world.rho1, world.rho2,
                                    with_det=with_det, lambda2=lam_true)
            series.lambda2[step], series.d_min[step] = metrics.lambda2, metrics.d_min
        override = np.full(n, metrics.lambda2) if sim.oracle else None
        out = (_tick_batched(agents, measured, wire.rx_xy, fresh, override, estimate)
               if agents.batched else
               _tick_per_agent(agents, ids, measured, wire.rx_xy, fresh, override, estimate))
        agents.adopt(out.est)
        series.record(step, out)
        if logged is not None:
            logged.tick(step, t, world.x, measured, out, metrics, series.health, sim.log_every)
        _publish(wire, step, measured, agents, out, sim.jitter_ticks, sim.loss_probability,
                 rng_loss, sent=step % cfg.state_every == 0)
        world.x = _step_world(cfg, world.x, out.v, out.omega, out.tau, world.wheel_base,
                              world.wheel_max, cfg.dt)
        step += 1
        if progress is not None:
            progress(step, steps)
    if logged is not None:
        logged.flush()
    return series.result(cfg, ids, steps, world.x)


@dataclass
class _World:
    """The true poses x (N, 3) and what the world's step and the fleet metrics need."""

    x: FloatArray
    wheel_base: FloatArray
    wheel_max: float
    rho1: float
    rho2: float

    @classmethod
    def start(cls, cfg: ExperimentConfig) -> _World:
        return cls(
            x=np.array([[r.start.x, r.start.y, r.start.theta] for r in cfg.robots], dtype=float),
            wheel_base=np.array([cfg.robot(rid).wheel_base for rid in cfg.robot_ids]),
            wheel_max=cfg.limits.wheel_speed_max,
            rho1=cfg.control.rho1,
            rho2=cfg.control.rho2,
        )


@dataclass
class _Agents:
    """The simulated agents: tick state and estimator stages.

    engine "batched" ticks the fleet at once (p, state); "per-agent" ticks each robot with its
    own (params[k], states[k]), as `fiedler agent` does. The estimator stage is per agent (the
    agent process's class) or, batched link state, the fleet's views at once: the same
    arithmetic (tests/test_experiments.py::test_batched_and_per_agent_engines_agree).
    """

    p: TickParams
    state: AgentState
    params: list[TickParams]
    states: list[AgentState]
    stages: list[AgentEstimator]
    settings: StageSettings
    views: LinkView
    vectorized: bool  # batched link state: no stages, `views` is every agent's view
    batched: bool
    alive: list[frozenset[int]]  # the peers each agent's stage waits for (all, in simulation)
    others: npt.NDArray[np.intp]  # (N, N − 1): row k lists every robot but k, in id order
    tracker: Lambda2Tracker | None  # batched link state from TRACK_FROM robots: the views' λ2
    truth: Lambda2Tracker | None  # the true λ2, tracked from TRACK_FROM robots

    @classmethod
    def start(cls, cfg: ExperimentConfig, p: TickParams, settings: StageSettings,
              engine: Literal["batched", "per-agent"]) -> _Agents:
        ids = cfg.robot_ids
        n = len(ids)
        params = [p.agent(k) for k in range(n)]
        states = [initial_agent_state(ap, cfg.seed) for ap in params]
        vectorized = engine == "batched" and p.kind == "linkstate"
        stages = [] if vectorized else [
            AgentEstimator(params[k], ids, settings, states[k].est) for k in range(n)
        ]
        return cls(p=p, state=initial_agent_state(p, cfg.seed), params=params, states=states,
                   stages=stages, settings=settings, views=empty_views(n, n),
                   vectorized=vectorized, batched=engine == "batched",
                   alive=[frozenset(ids) - {rid} for rid in ids], others=_peer_tables(n),
                   tracker=(Lambda2Tracker(n, n, p.rho1, p.rho2)
                            if vectorized and n >= TRACK_FROM else None),
                   truth=Lambda2Tracker(1, n, p.rho1, p.rho2) if n >= TRACK_FROM else None)

    def adopt(self, est: FloatArray) -> None:
        """Hand the tick's estimator states (N, 5) back to the stages (a diverged one restarts)."""
        for k, stage in enumerate(self.stages):
            stage.adopt(est[k])

    def released(self, k: int) -> bool:
        """Whether agent k is released (what its estimator stage is told)."""
        return bool(self.state.released[k] if self.batched else self.states[k].released[0])


@dataclass
class _Wire:
    """Messages in flight and what each agent last received from each peer.

    A ring of what was published at each of the last D ticks (positions, link-state views,
    the stages' messages) and the tick at which each (slot, receiver, sender) copy arrives
    (−1: lost or not sent). rx_xy (N, N, 2) and rx_frame (N, N): the newest position heard
    from each peer, and its tick (−1: never), which the control law uses.
    """

    pos: FloatArray  # (D, N, 2)
    pos_tick: npt.NDArray[np.int64]  # (D,)
    vxy: FloatArray  # (D, N, N, 2)
    vstamp: npt.NDArray[np.int64]  # (D, N, N)
    msgs: list[list[PeerMessage]]
    arrive: npt.NDArray[np.int64]  # (D, N, N)
    latency: npt.NDArray[np.int64]  # (N, N) 1 + delay_ticks
    rx_xy: FloatArray
    rx_frame: npt.NDArray[np.int64]

    @property
    def depth(self) -> int:
        return self.pos_tick.shape[0]

    @classmethod
    def empty(cls, n: int, delay_ticks: int, jitter_ticks: int) -> _Wire:
        depth = 2 + delay_ticks + jitter_ticks
        return cls(
            pos=np.zeros((depth, n, 2)),
            pos_tick=np.full(depth, -1, dtype=np.int64),
            vxy=np.zeros((depth, n, n, 2)),
            vstamp=np.full((depth, n, n), UNKNOWN, dtype=np.int64),
            msgs=[[] for _ in range(depth)],
            arrive=np.full((depth, n, n), -1, dtype=np.int64),
            latency=np.full((n, n), 1 + delay_ticks, dtype=np.int64),
            rx_xy=np.zeros((n, n, 2)),
            rx_frame=np.full((n, n), -1, dtype=np.int64),
        )


@dataclass(frozen=True)
class _TickResult:
    """What the fleet's tick decided, per robot (arrays of length N)."""

    v: FloatArray
    omega: FloatArray
    tau: FloatArray  # (N, 2) single-integrator velocity (zero when holding)
    est: FloatArray  # (N, 5)
    lam_hat: FloatArray
    released: npt.NDArray[np.bool_]
    health: npt.NDArray[np.int64]
    diags: FleetDiagnostics | list[Diagnostics]


@dataclass
class _Series:
    """The recorded time series, filled tick by tick (see SimResult)."""

    pose: FloatArray
    lambda2: FloatArray
    d_min: FloatArray
    lam_hat: FloatArray
    released: npt.NDArray[np.bool_]
    command: FloatArray
    health: npt.NDArray[np.int64]

    @classmethod
    def empty(cls, steps: int, n: int) -> _Series:
        return cls(
            pose=np.empty((steps, n, 3)),
            lambda2=np.full(steps, np.nan),
            d_min=np.full(steps, np.nan),
            lam_hat=np.empty((steps, n)),
            released=np.empty((steps, n), dtype=bool),
            command=np.empty((steps, n, 2)),
            health=np.zeros((steps, n), dtype=np.int64),
        )

    def record(self, step: int, out: _TickResult) -> None:
        self.lam_hat[step], self.released[step] = out.lam_hat, out.released
        self.command[step, :, 0], self.command[step, :, 1] = out.v, out.omega
        self.health[step] = out.health

    def result(self, cfg: ExperimentConfig, ids: list[int], steps: int,
               final_pose: FloatArray) -> SimResult:
        return SimResult(
            config=cfg, ids=ids, t=np.arange(steps) * cfg.dt, pose=self.pose,
            lambda2=self.lambda2, d_min=self.d_min, lambda2_hat=self.lam_hat,
            released=self.released, command=self.command, health=self.health,
            final_pose=final_pose,
        )


def _measure(x: FloatArray, noise_m: float, noise_rad: float,
             rng: np.random.Generator) -> FloatArray:
    """This frame's mocap poses: the true ones plus Gaussian noise (position, then heading)."""
    measured = x.copy()
    if noise_m > 0.0:
        measured[:, :2] += rng.normal(0.0, noise_m, (x.shape[0], 2))
    if noise_rad > 0.0:
        measured[:, 2] += rng.normal(0.0, noise_rad, x.shape[0])
    return measured


def _deliver(wire: _Wire, step: int, measured: FloatArray, agents: _Agents,
             reach: float) -> None:
    """Deliver what arrives now, oldest publication first.

    A copy is used only from a sender within reach (its own position in the message): the
    rule of AgentEstimator.receive, which applies it (and notes who is far) for the stages.
    """
    if not agents.vectorized:
        for slot in sorted(range(wire.depth), key=lambda sl: int(wire.pos_tick[sl])):
            for i, j in zip(*np.nonzero(wire.arrive[slot] == step), strict=True):
                agents.stages[i].receive(wire.msgs[slot][j], (measured[i, 0], measured[i, 1]))
    sim_kernels.deliver(step, wire.arrive, wire.pos_tick, wire.pos, measured, reach * reach,
                        wire.rx_xy, wire.rx_frame, agents.vectorized, agents.views.xy,
                        agents.views.stamp, wire.vxy, wire.vstamp)


def _estimate(agents: _Agents, step: int, measured: FloatArray) -> EstimateInput:
    """Every agent's estimator stage for this tick: the fleet's views, or stage by stage."""
    if agents.vectorized:
        own = np.arange(measured.shape[0])
        agents.views.xy[own, own] = measured[:, :2]  # linkstate.with_own_pose, in place
        agents.views.stamp[own, own] = step
        return _linkstate_estimates(agents, step)
    return _stack_estimates([
        stage.step(step, (float(measured[k, 0]), float(measured[k, 1])), agents.alive[k],
                   agents.released(k))
        for k, stage in enumerate(agents.stages)
    ])


def _tick_batched(agents: _Agents, measured: FloatArray, rx_xy: FloatArray,
                  fresh: npt.NDArray[np.bool_], override: FloatArray | None,
                  estimate: EstimateInput) -> _TickResult:
    """One `fleet_tick` of the whole fleet, each robot with the peers it heard from."""
    others, rows = agents.others, np.arange(measured.shape[0])[:, None]
    peer_xy = rx_xy[rows, others]
    out: FleetOutput = fleet_tick(
        measured, peer_xy, np.zeros((*peer_xy.shape[:2], 5)), fresh[rows, others], agents.p,
        agents.state, override, estimate=estimate,
    )
    agents.state = out.state
    return _TickResult(v=out.v, omega=out.omega, tau=out.tau, est=out.state.est,
                       lam_hat=out.diag.lambda2_hat, released=out.diag.released,
                       health=out.diag.health, diags=out.diag)


def _tick_per_agent(agents: _Agents, ids: list[int], measured: FloatArray, rx_xy: FloatArray,
                    fresh: npt.NDArray[np.bool_], override: FloatArray | None,
                    estimate: EstimateInput) -> _TickResult:
    """`agent_tick` robot by robot with only the peers it heard from (`fiedler agent`)."""
    n, others = measured.shape[0], agents.others
    v, omega = np.zeros(n), np.zeros(n)
    tau, est = np.zeros((n, 2)), np.zeros((n, 5))
    lam_hat, released = np.zeros(n), np.zeros(n, dtype=bool)
    health = np.zeros(n, dtype=np.int64)
    diags = []
    for k in range(n):
        peers = others[k][fresh[k, others[k]]]
        o = agent_tick(
            measured[k],
            np.asarray([ids[j] for j in peers]),
            rx_xy[k, peers],
            np.zeros((len(peers), 5)),
            agents.params[k],
            agents.states[k],
            None if override is None else float(override[k]),
            estimate=_row(estimate, k),
        )
        agents.states[k] = o.state
        v[k], omega[k], est[k] = o.v, o.omega, o.est
        lam_hat[k], released[k] = o.diag.lambda2_hat, o.diag.released
        health[k] = o.diag.health
        tau[k] = o.diag.tau if o.diag.released and o.diag.trusted else (0.0, 0.0)
        diags.append(o.diag)
    return _TickResult(v=v, omega=omega, tau=tau, est=est, lam_hat=lam_hat, released=released,
                       health=health, diags=diags)


def _publish(wire: _Wire, step: int, measured: FloatArray, agents: _Agents, out: _TickResult,
             jitter_ticks: int, loss_probability: float, rng: np.random.Generator,
             sent: bool = True) -> None:
    """Publish: each copy to each peer arrives 1 + delay (+ jitter) ticks later, or is lost.

    sent=False (a frame between two of cfg.state_every): the messages are made, as the agent
    process makes them, and go to nobody. The loss draws are taken all the same, so a seed
    loses the same copies of the frames that are sent whatever state_every is.
    """
    n = measured.shape[0]
    slot = step % wire.depth
    wire.pos[slot] = measured[:, :2]
    wire.pos_tick[slot] = step
    if agents.vectorized:
        wire.vxy[slot] = agents.views.xy  # what was sent
        wire.vstamp[slot] = agents.views.stamp
    else:
        wire.msgs[slot] = [
            stage.message(step, (float(measured[k, 0]), float(measured[k, 1])),
                          float(out.lam_hat[k]), bool(out.released[k]))
            for k, stage in enumerate(agents.stages)
        ]
    due = wire.arrive[slot]
    np.add(wire.latency, step, out=due)
    if jitter_ticks > 0:
        due += rng.integers(0, jitter_ticks + 1, (n, n))
    own = np.arange(n)
    due[own, own] = -1  # nobody receives its own copy
    if loss_probability > 0.0:
        due[rng.random((n, n)) < loss_probability] = -1
    if not sent:
        due[:] = -1


def _linkstate_estimates(agents: _Agents, frame: int) -> EstimateInput:
    """`AgentEstimator.step` of kind linkstate for the whole fleet at once (the same kernels,
    batched: each view's λ2 exact below TRACK_FROM robots, tracked from there on)."""
    lam, complete, health = stage_estimate(
        agents.tracker, agents.views, frame, agents.settings.max_age_frames, agents.p.rho1,
        agents.p.rho2, agents.state.released, LAMBDA2_SPLIT, HEALTH_INCOMPLETE,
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
        settle=np.array([e.settle for e in parts], dtype=bool),  # per agent (release wave)
    )


def _row(e: EstimateInput, k: int) -> EstimateInput:
    return EstimateInput(e.est[k:k + 1], e.lam_hat[k:k + 1], e.advanced[k:k + 1],
                         e.agree[k:k + 1], e.health[k:k + 1],
                         e.settle if np.ndim(e.settle) == 0 else e.settle[k:k + 1])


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
    return sim_kernels.step_unicycles(x, np.ascontiguousarray(v, dtype=np.float64),
                                  np.ascontiguousarray(omega, dtype=np.float64), wheel_base,
                                  float(wheel_max), float(dt))


RELEASED_BLOCK_TICKS = 500  # ticks per compiled call (fewer for large fleets: its buffers)
BLOCK_BUFFER_FLOATS = 4_000_000  # the per-tick buffers' (K, N, N) bound


@dataclass
class _ReleasedBlock:
    """The released fleet's ticks in compiled blocks (sim.kernels.released_block).

    Only a batched link-state run whose law is decentralized, with no oracle, no jitter and
    unicycles, and only once every robot is released: from then on no tick changes what the
    next one decides in Python (a released link-state robot stays released; its health bits
    are λ2's split alone). The mocap noise and the loss draws of a block are taken at once
    from the run's generators, which gives the bits of tick-by-tick draws; a block cut short
    (a true pose not finite) puts the generators back where its last tick left them.
    """

    cfg: ExperimentConfig
    p: TickParams
    ids: list[int]
    reach2: float
    max_age: int
    with_det: bool
    ka: FloatArray
    metrics: FloatArray  # λ2, det M, d_min, pair i, pair j of the last fleet metrics
    draws: tuple[int, int]  # standard normals per tick: positions (2N or 0), headings (N or 0)
    fleet_every: int
    law_cache: tuple  # tick_terms' neighbour pair weights, kept from block to block

    @classmethod
    def start(cls, cfg: ExperimentConfig, p: TickParams, agents: _Agents, reach: float,
              max_age: int, with_det: bool, fleet_every: int) -> _ReleasedBlock | None:
        sim = cfg.sim
        if not (agents.vectorized and not sim.oracle and sim.jitter_ticks == 0
                and sim.dynamics == "unicycle" and p.mode == "decentralized"):
            return None
        n = len(cfg.robot_ids)
        return cls(cfg=cfg, p=p, ids=cfg.robot_ids, reach2=reach * reach, max_age=max_age,
                   with_det=with_det, ka=np.array(p.kernel_args, dtype=np.float64),
                   metrics=np.zeros(5),
                   draws=(2 * n if sim.pose_noise_m > 0.0 else 0,
                          n if sim.pose_noise_rad > 0.0 else 0),
                   fleet_every=fleet_every, law_cache=kernels.law_cache(n, n - 1))

    def ready(self, agents: _Agents, world: _World) -> bool:
        return bool(agents.state.released.all()) and bool(np.isfinite(world.x).all())

    def run(self, step: int, steps: int, world: _World, wire: _Wire, agents: _Agents,
            series: _Series, logged: LogBuffer | None, metrics: FleetMetrics | None,
            rng_mocap: np.random.Generator, rng_loss: np.random.Generator
            ) -> tuple[int, FleetMetrics | None]:
        """One compiled block from `step`: returns the next step and the last fleet metrics."""
        cfg, sim, p, n = self.cfg, self.cfg.sim, self.p, len(self.ids)
        k = max(1, min(steps - step, RELEASED_BLOCK_TICKS, BLOCK_BUFFER_FLOATS // (n * n)))
        states = (rng_mocap.bit_generator.state, rng_loss.bit_generator.state)
        noise = self._noise(rng_mocap, k, n)
        loss_u = (rng_loss.random((k, n, n)) if sim.loss_probability > 0.0
                  else np.zeros((1, 1, 1)))
        if metrics is not None:
            i, j = self.ids.index(metrics.d_min_pair[0]), self.ids.index(metrics.d_min_pair[1])
            self.metrics[:] = metrics.lambda2, metrics.det_m, metrics.d_min, i, j
        with_log = logged is not None
        rows = k if with_log else 1
        meas = np.zeros((rows, n, 3))
        packed = np.zeros((k, n, kernels.N_OUT))
        fleet = np.zeros((rows, 3))
        pair = np.zeros((rows, 2), dtype=np.int64)
        cmd = np.zeros((k, n, 2))
        tracker, truth = agents.tracker, agents.truth
        frame = (noise, self.draws[0] > 0, self.draws[1] > 0, self.reach2,
                 agents.settings.max_age_frames)
        wire_arrays = (wire.arrive, wire.pos_tick, wire.pos, wire.vxy, wire.vstamp,
                       wire.latency, wire.rx_xy, wire.rx_frame)
        law = (LAMBDA2_SPLIT, HEALTH_DISCONNECTED, self.max_age, agents.others,
               agents.state.released, p.goals, p.fgain, p.movable, p.no_obstacles, p.no_tau_c,
               p.no_beta, p.local_graph == "induced", self.ka, self.law_cache)
        world_args = (cfg.state_every, loss_u, float(sim.loss_probability), world.wheel_base,
                      float(world.wheel_max), float(cfg.dt))
        rho = (float(p.rho1), float(p.rho2), float(world.rho1), float(world.rho2))
        outs = (meas, series.lam_hat[step:step + k], series.health[step:step + k], cmd, packed,
                fleet, pair, series.lambda2[step:step + k], series.d_min[step:step + k])
        args = (step, k, self.fleet_every, world.x, frame, wire_arrays, agents.views.xy,
                agents.views.stamp, law, world_args, rho, self.with_det, with_log, self.metrics,
                series.pose[step:step + k], outs)
        if tracker is None:
            done, solves = sim_kernels.released_block(*args), 0
        else:
            done, solves = sim_kernels.released_block_tracked(
                *args, (LAMBDA2_TOL, TRACK_ITERS), tracker.state, truth.state)
        if done < k:  # the generators as if only `done` ticks had drawn
            rng_mocap.bit_generator.state, rng_loss.bit_generator.state = states
            self._noise(rng_mocap, done, n)
            if sim.loss_probability > 0.0:
                rng_loss.random((done, n, n))
        if tracker is not None:
            tracker.asked += done * n
            tracker.solves += solves
        series.released[step:step + done] = True
        series.command[step:step + done] = cmd[:done]
        st = agents.state
        agents.state = AgentState(est=np.zeros((n, 5)), released=st.released, hist=st.hist,
                                  ticks=st.ticks + done, n_new=st.n_new + done)
        ids = self.ids
        metrics = FleetMetrics(lambda2=float(self.metrics[0]), det_m=float(self.metrics[1]),
                               d_min=float(self.metrics[2]),
                               d_min_pair=(ids[int(self.metrics[3])], ids[int(self.metrics[4])]))
        if logged is not None and done > 0:
            logged.block(step, done, cfg.dt, sim.log_every, series, meas, cmd, packed, fleet,
                         pair)
        return step + done, metrics

    def _noise(self, rng: np.random.Generator, k: int, n: int) -> FloatArray:
        """k ticks of _measure's draws: position noise (k, N, 0:2), heading noise (k, N, 2)."""
        a, b = self.draws
        if a + b == 0 or k == 0:
            return np.zeros((max(k, 1), n, 3))
        z = rng.standard_normal((k, a + b))
        noise = np.zeros((k, n, 3))
        if a:
            noise[:, :, :2] = 0.0 + self.cfg.sim.pose_noise_m * z[:, :a].reshape(k, n, 2)
        if b:
            noise[:, :, 2] = 0.0 + self.cfg.sim.pose_noise_rad * z[:, a:]
        return noise


def warm_blocks(base: ExperimentConfig, tracked: bool = False) -> None:
    """Compile (or load from numba's cache) the released fleet's compiled ticks: a few ticks of
    `base`'s law on two robots (released at once), and with `tracked` on a 6 × 6 grid, whose
    views are tracked. A sweep's workers would otherwise compile them at once (numba #4807)."""
    from fiedler.agent.sim.scenarios import formation_grid

    data = base.model_dump(mode="json")
    data.update(release={"hold_s": 0.0}, estimator={"kind": "linkstate"}, sim={})
    data["control"]["mode"] = "decentralized"
    simulate(parse_config(formation_grid(data, 1, 2, duration=1.0)), n_ticks=4)
    if tracked:
        simulate(parse_config(formation_grid(data, 6, 6, duration=1.0)), n_ticks=40)

