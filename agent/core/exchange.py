"""One agent's estimator stage: what it hears of its peers → the λ̂2 its control step uses.

`AgentEstimator` turns the peer messages an agent received into an `EstimateInput` for the
tick, and says what the agent sends next (`PeerMessage`). Three kinds (estimator.kind):

- linkstate: merge the peers' views of the fleet (agent.core.linkstate), compute λ2 of the
  fresh part exactly (from TRACK_FROM robots on, tracked within a certified LAMBDA2_TOL).
  Untrusted while the view is incomplete before the first release, or when it shows a split
  graph.
- yang: the Yang et al. estimator in numbered rounds (agent.core.rounds). Untrusted when a
  round is late, when neighbours' λ̂2 disagree by more than health_tolerance, or (audit on)
  when λ̂2 is far from λ2 of the link-state view, which the agent keeps as well.
- power: Yang et al.'s power iteration as one exact step a round (agent.core.power), in the
  same rounds and with the same health flags as yang.

Messages are used only from peers that may matter: whose own position is within
max(ρ2, R) + candidate_margin_m of ours. Pure and deterministic (ticks, no clock, no I/O):
the simulator's per-agent engine and the agent process run this very class.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from fiedler.agent.core.estimator import consensus_weights, round_ticks
from fiedler.agent.core.linkstate import (
    TRACK_FROM,
    UNKNOWN,
    Lambda2Tracker,
    LinkView,
    fresh_entries,
    stage_estimate,
    view_lambda2,
)
from fiedler.agent.core.power import (
    CAUTION_EPOCHS,
    FLIPS,
    PHASE,
    RUN,
    SEED,
    Y,
    epoch_end,
    power_alpha,
    power_round,
)
from fiedler.agent.core.record import record
from fiedler.agent.core.rounds import ROUND_KINDS, RoundBook, RoundData
from fiedler.agent.core.tick import (
    HEALTH_AUDIT,
    HEALTH_DISAGREE,
    HEALTH_DISCONNECTED,
    HEALTH_INCOMPLETE,
    HEALTH_STALE,
    EstimateInput,
    TickParams,
    yang_round,
)

FloatArray = npt.NDArray[np.float64]
Est = tuple[float, float, float, float, float]

STALE_ROUNDS = 10  # rounds after a late one during which the estimate stays flagged stale
LAMBDA2_SPLIT = 1e-6  # λ2 at or below this: the graph is split (a meaningful tolerance)


@record
class PeerMessage:
    """What an agent sends with its state after a tick (the wire schema encodes it)."""

    robot_id: int
    frame: int  # mocap frame of the tick
    x: float  # measured position at that frame [m]
    y: float
    lambda2_hat: float
    released: bool
    round: int  # rounds done (yang), r
    round_xy: tuple[float, float]  # x(r)
    round_est: Est  # s(r)
    prev_xy: tuple[float, float]  # x(r − 1)
    prev_est: Est  # s(r − 1)
    # The link-state view, one (robot id, stamp, x, y) per robot with a known entry: the
    # wire's layout, so a decoded AgentState (agent/net/wire.py) is a PeerMessage as it is.
    view: tuple[tuple[int, int, float, float], ...]


@dataclass(frozen=True, slots=True)
class StageSettings:
    """Timing of the estimator stage in ticks (agent.params.stage_settings reads the config)."""

    max_age_frames: int  # link-state entries older than this leave the graph
    timeout_ticks: int  # yang: longest wait for a silent candidate
    margin: float  # [m] candidate margin beyond ρ2 / R
    integrate_span: bool = True  # yang: a round integrates the ticks it spanned (round_ticks)
    release_wave: bool = True  # yang: a released neighbour vouches for an agreeing estimate


class AgentEstimator:
    """The estimator stage of one agent (B = 1)."""

    def __init__(self, params: TickParams, fleet_ids: list[int], settings: StageSettings,
                 est0: FloatArray) -> None:
        if len(params.robot_ids) != 1:
            raise ValueError("AgentEstimator is one agent's: params must have B = 1")
        self.p = params
        self.rid = params.robot_ids[0]
        self.ids = list(fleet_ids)
        self.index = {rid: k for k, rid in enumerate(self.ids)}
        self.s = settings
        self.reach = max(params.rho2, params.R) + settings.margin
        n = len(self.ids)
        self.view = LinkView(np.zeros((1, n, 2)), np.full((1, n), UNKNOWN, dtype=np.int64))
        self._stamps: list[int] = [UNKNOWN] * n  # view.stamp[0] as a list (receive's compares)
        # Yang without the audit uses nothing of the view: neither merge nor λ2 of it.
        self.needs_view = params.kind == "linkstate" or params.audit
        # Large views (link state, or Yang's audit): λ2 tracked from tick to tick within a
        # certified LAMBDA2_TOL (issue 19).
        self.tracker = (Lambda2Tracker(1, n, params.rho1, params.rho2)
                        if self.needs_view and n >= TRACK_FROM else None)
        self.book = RoundBook()
        self.round = 0
        self.est = np.asarray(est0, dtype=float).reshape(1, 5)
        self.prev_est = self.est.copy()
        self.round_xy: tuple[float, float] | None = None
        self.prev_xy: tuple[float, float] | None = None
        self.peer_lam: dict[int, tuple[int, float]] = {}  # peer → (round, λ̂2 at that round)
        self.peer_released: dict[int, tuple[int, bool]] = {}  # peer → (frame, released)
        self.late_rounds = 0  # rounds that went on without a silent candidate
        self.last_late = -(10**9)  # round number of the last late round
        self.lam_view = 0.0
        self.complete = False
        self.stale_ticks = 0
        self.credit = 0  # ticks of the last round's ODE time not yet entered in the window
        self.rounds_kind = params.kind in ROUND_KINDS
        # kind power: the last read-outs (the settling window); λ̂2 is the newest
        self.power_window: deque[float] = deque(maxlen=params.window_ticks)
        self.restart_wanted = False  # kind power: an edge went one-sided; start y afresh
        self.power_alpha = power_alpha(n)  # kind power: the epoch's step, common to the fleet
        self.caution = 0  # kind power: epochs left with the cautious step (after a fresh start)
        self.flips = 0  # kind power: rounds in a row in which y changed sign
        self.reseed = np.random.default_rng([self.rid, 20])  # kind power: ξ of a fresh start

    # -- receiving --------------------------------------------------------------------------
    def receive(self, msg: PeerMessage, own_xy: tuple[float, float] | None) -> bool:
        """Take one peer message; False when it was ignored (sender out of reach).

        Anything with PeerMessage's fields will do: the agent hands over the wire's decoded
        AgentState as it is (no copy per message)."""
        if msg.robot_id == self.rid or msg.robot_id not in self.index:
            return False
        if own_xy is not None and np.hypot(msg.x - own_xy[0], msg.y - own_xy[1]) >= self.reach:
            self.book.saw(msg.robot_id, msg.x, msg.y)  # known, and not a neighbour to wait for
            return False
        if msg.view and self.needs_view:
            index = self.index
            known = self._stamps  # a list mirror of view.stamp[0]: cheap compares per entry
            vxy, vst = self.view.xy[0], self.view.stamp[0]
            for vid, stamp, x, y in msg.view:
                i = index.get(vid, -1)
                if i >= 0 and stamp > known[i]:
                    known[i] = stamp
                    vst[i] = stamp
                    vxy[i] = (x, y)
        if self.rounds_kind:
            r = msg.round
            self.book.add(msg.robot_id, r, RoundData(*msg.round_xy, msg.round_est))
            if r > 0:
                self.book.add(msg.robot_id, r - 1, RoundData(*msg.prev_xy, msg.prev_est))
            lam = ((self.p.gains.k3 / self.p.gains.k2) * (1.0 - msg.round_est[2])
                   if self.p.kind == "yang" else msg.lambda2_hat)
            if r >= self.peer_lam.get(msg.robot_id, (-1, 0.0))[0]:
                self.peer_lam[msg.robot_id] = (r, lam)
            if msg.frame >= self.peer_released.get(msg.robot_id, (-1, False))[0]:
                self.peer_released[msg.robot_id] = (msg.frame, msg.released)
        return True

    def forget(self, peer: int) -> None:
        """A peer left (liveliness): its rounds go; its view entry ages out by itself."""
        self.book.forget(peer)
        self.peer_lam.pop(peer, None)

    # -- one tick ---------------------------------------------------------------------------
    def step(self, frame: int, own_xy: tuple[float, float], alive: set[int] | frozenset[int],
             released: bool) -> EstimateInput:
        """The estimate for this tick's control step; advances a Yang round when it can."""
        k = self.index[self.rid]
        self.view.xy[0, k] = own_xy
        self.view.stamp[0, k] = frame
        self._stamps = self.view.stamp[0].tolist()
        if self.p.kind == "linkstate":
            lam, complete, health = stage_estimate(
                self.tracker, self.view, frame, self.s.max_age_frames, self.p.rho1, self.p.rho2,
                np.array([released]), LAMBDA2_SPLIT, HEALTH_INCOMPLETE, HEALTH_DISCONNECTED)
            self.lam_view, self.complete = float(lam[0]), bool(complete[0])
            return EstimateInput(
                est=self.est, lam_hat=lam, advanced=np.ones(1, bool), agree=complete,
                health=health, settle=False,
            )
        if self.needs_view:  # the audit's reference
            fresh = fresh_entries(self.view, frame, self.s.max_age_frames)
            self.complete = bool(fresh.all())
            lam = (self.tracker(self.view.xy, fresh) if self.tracker is not None
                   else view_lambda2(self.view.xy, fresh, self.p.rho1, self.p.rho2))
            self.lam_view = float(lam[0])
        return self._round_step(own_xy, alive)

    def _round_step(self, own_xy: tuple[float, float], alive: set[int] | frozenset[int]
                    ) -> EstimateInput:
        """Kinds yang and power: a round when its inputs are in, then the estimate's health."""
        if self.round_xy is None:  # round 0 is where we stand at the first tick
            self.round_xy = self.prev_xy = own_xy
        advanced = False
        inputs = self.book.inputs(self.round, self.round_xy, alive, self.reach,
                                  self.s.timeout_ticks)
        if inputs is not None:
            if self.p.kind == "power":
                new, lam_read, ask, self.power_alpha = power_round(
                    self.est[0], self.prev_est[0], self.rid, self.round_xy,
                    np.array(inputs.ids, np.int64), inputs.xy, inputs.est, inputs.prev_est,
                    self.round,
                    len(self.ids), self.power_alpha, self.p.rho1, self.p.rho2,
                    self.restart_wanted, self.reseed, 1.0 if self.caution > 0 else 0.0)
                if epoch_end(self.round + 1, len(self.ids)):
                    self.restart_wanted = False  # proposed with this epoch's exponent
                    self.caution = max(self.caution - 1, 0)
                    if new[PHASE] == SEED:  # a fresh start, granted everywhere this round
                        self.caution = CAUTION_EPOCHS
                # y changing sign round after round: the λ_N mode won (a step too big for a
                # dense graph); ask for a fresh start, after which α is the cautious one.
                flipped = new[Y] * self.est[0, Y] < 0.0 and self.est[0, PHASE] == RUN
                self.flips = self.flips + 1 if flipped else 0
                ask |= self.flips >= FLIPS
                # A one-sided edge (we went on without a neighbour) or a split epoch: Σ y
                # may no longer be 0, and the mean mode would win; ask for a fresh start.
                self.restart_wanted |= ask or bool(inputs.late)
                if not math.isnan(lam_read):
                    self.power_window.append(lam_read)
                ticks = 1
                new = new.reshape(1, 5)
            else:
                ticks = self._round_ticks(inputs.xy)
                new = yang_round(
                    self.est, np.array([self.round_xy]), inputs.xy[None], inputs.est[None],
                    np.ones((1, len(inputs.ids)), bool), self.p, ticks,
                )
            self.prev_est, self.est = self.est, new
            self.prev_xy, self.round_xy = self.round_xy, own_xy
            self.round += 1
            self.credit = ticks
            self.stale_ticks = 0
            if inputs.late:
                self.late_rounds += 1
                self.last_late = self.round
        else:
            self.stale_ticks += 1
        if self.credit > 0:  # one window entry per tick of ODE time the estimate integrated
            advanced = True
            self.credit -= 1
        health = 0
        if self.p.kind == "power":
            # The newest read-out alone: a mean of three lagged ~0.25 s behind λ2 as Exp 1's
            # robots aggregate (p95 0.12 against 0.086; docs/decisions.md §51).
            lam = self.power_window[-1] if self.power_window else 0.0
            if not self.power_window or self.est[0, PHASE] != RUN:
                health |= HEALTH_STALE  # no read-out yet: the first rounds, or a fresh start
        else:
            lam = float((self.p.gains.k3 / self.p.gains.k2) * (1.0 - self.est[0, 2]))
        if self.round - self.last_late < STALE_ROUNDS or self.stale_ticks > self.s.timeout_ticks:
            health |= HEALTH_STALE
        near = [(peer, pl) for peer, (r, pl) in self.peer_lam.items()
                if peer in alive and r >= self.round - 1 and self._is_neighbour(peer)]
        agree = all(abs(pl - lam) <= self.p.neighbor_tolerance * abs(lam) for _, pl in near)
        # A released neighbour's estimate passed its settling test: ours within
        # neighbor_tolerance of it is settled with it (no window of our own, and that
        # neighbour's agreement stands for the others', which health still bounds).
        vouched = self.s.release_wave and any(
            self.peer_released.get(peer, (0, False))[1]
            and abs(pl - lam) <= self.p.neighbor_tolerance * abs(lam) for peer, pl in near)
        agree = agree or vouched
        if any(abs(pl - lam) > self.p.health_tolerance * abs(lam) for _, pl in near):
            health |= HEALTH_DISAGREE
        if self.p.audit and self.complete and \
                abs(lam - self.lam_view) > self.p.audit_tolerance * max(self.lam_view, 1e-9):
            health |= HEALTH_AUDIT
        if lam <= LAMBDA2_SPLIT:
            health |= HEALTH_DISCONNECTED
        return EstimateInput(
            est=self.est, lam_hat=np.array([lam]), advanced=np.array([advanced]),
            agree=np.array([agree]), health=np.array([health], dtype=np.int64),
            settle=not ((vouched or self._power_settled()) and health == 0),
        )

    def _power_settled(self) -> bool:
        """Kind power: the window's two halves agree in mean within the release tolerance.

        The exact step converges geometrically, so a transient shows as drift between the
        halves; pose noise moves λ2 of the measured graph by 1–2.5 % a round and would keep a
        max − min spread above 1 % for ever (docs/decisions.md §51)."""
        w = self.power_window
        if self.p.kind != "power" or len(w) < (w.maxlen or 0):
            return False
        half = len(w) // 2
        vals = list(w)
        first, second = sum(vals[:half]) / half, sum(vals[half:]) / (len(vals) - half)
        return abs(second - first) <= self.p.tolerance * abs(second)

    def _round_ticks(self, peer_xy: FloatArray) -> int:
        """Ticks of ODE time this round integrates: its wall-clock span, within the bound."""
        span = self.stale_ticks + 1
        if not self.s.integrate_span or span == 1:
            return 1
        assert self.round_xy is not None
        d = np.hypot(peer_xy[:, 0] - self.round_xy[0], peer_xy[:, 1] - self.round_xy[1])
        c = consensus_weights(d, self.p.rho1, self.p.rho2, self.p.consensus,
                              self.p.consensus_rho1) * (d < self.p.rho2)
        g = self.p.gains
        return round_ticks(span, g.k3 * (1.0 - float(self.est[0, 2])), float(c.sum()), g,
                           self.p.dt)

    def _is_neighbour(self, peer: int) -> bool:
        last = self.book.last_xy(peer)
        if last is None or self.round_xy is None:
            return False
        return bool(np.hypot(last[0] - self.round_xy[0], last[1] - self.round_xy[1]) < self.p.rho2)

    def adopt(self, est: FloatArray) -> None:
        """Take the tick's estimator state back (it restarts a diverged one)."""
        if self.p.kind == "yang":
            self.est = np.asarray(est, dtype=float).reshape(1, 5)

    # -- sending ----------------------------------------------------------------------------
    def message(self, frame: int, own_xy: tuple[float, float], lam_hat: float,
                released: bool) -> PeerMessage:
        """What to send after this tick."""
        stamps = self.view.stamp[0].tolist()
        known = [i for i, st in enumerate(stamps) if st != UNKNOWN]
        rxy = self.round_xy if self.round_xy is not None else own_xy
        pxy = self.prev_xy if self.prev_xy is not None else rxy
        vxy = self.view.xy[0].tolist()
        ids = self.ids
        return PeerMessage(
            robot_id=self.rid, frame=frame, x=own_xy[0], y=own_xy[1],
            lambda2_hat=lam_hat, released=released, round=self.round,
            round_xy=(float(rxy[0]), float(rxy[1])),
            round_est=tuple(self.est[0].tolist()),  # type: ignore[arg-type]
            prev_xy=(float(pxy[0]), float(pxy[1])),
            prev_est=tuple(self.prev_est[0].tolist()),  # type: ignore[arg-type]
            view=tuple((ids[i], stamps[i], vxy[i][0], vxy[i][1]) for i in known),
        )


def peer_scope(own_xy: tuple[float, float], seen_xy: dict[int, tuple[float, float]],
               heard: set[int], peers: frozenset[int] | set[int], join_m: float, drop_m: float
               ) -> tuple[list[int], list[int]]:
    """Whom to start and stop hearing (docs/decisions.md §24): (join, drop), sorted.

    A peer not heard joins when its last mocap position is within join_m of own_xy, or
    when none is known (never seen, e.g. occluded from the start: hear it to be safe). A
    heard peer is dropped only when it is known to be farther than drop_m (≥ join_m, so a
    peer on the boundary does not flap).
    """
    join: list[int] = []
    drop: list[int] = []
    ox, oy = own_xy
    for rid in sorted(peers):
        p = seen_xy.get(rid)
        d = math.inf if p is None else math.hypot(p[0] - ox, p[1] - oy)
        if rid not in heard and (p is None or d <= join_m):
            join.append(rid)
        elif rid in heard and p is not None and d > drop_m:
            drop.append(rid)
    return join, drop
