"""The agent process loop: one robot's brain on Zenoh (`fiedler agent CONFIG --id K`).

Threads: Zenoh callbacks only hand raw payloads to an `Inbox` (bounded deques under one
condition variable), and in real time the peers' states wait in Zenoh ring channels that the
agent's thread drains at each wake-up (no Python on Zenoh's thread per peer message); everything
else (decoding, validation, the tick, publishing) runs on the
agent's own thread in `AgentLoop.run`, which wakes on every mocap frame of its robot.

Per mocap frame n (docs/runtime.md, "Agent"):
1. decode and validate the own pose; occluded / invalid / absent → publish a zero command;
2. drop neighbour states by the age policy: a peer state computed from mocap frame f is used
   at frame n only if n − f ≤ round(neighbor_max_age_s · rate_hz) (counter `stale_dropped`);
   peers whose liveliness token disappeared are forgotten at once (counter `peers_left`),
   in lockstep at the first frame they have no state for (their last ones still count);
3. lockstep only: wait (with a deadline) until every live peer's state of frame f is in, f
   the last frame before n on which states are sent (n − 1 when cfg.state_every is 1), and
   use exactly that one (the simulator's one-tick-old information);
4. `agent_tick` with peers sorted by id; publish one Output for frame n: the Command, the
   AgentState (on frames n % cfg.state_every == 0) and (at diag_hz) the Diag in one message
   (wire.encode_output).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.core import kernels
from fiedler.agent.core.exchange import AgentEstimator, peer_scope
from fiedler.agent.core.tick import agent_tick, health_names, initial_agent_state
from fiedler.agent.net import wire
from fiedler.agent.net.plain_json import json_clean
from fiedler.agent.net.streams import declare_logged_publisher
from fiedler.agent.params import agent_params, stage_settings
from fiedler.agent.runtime.inbox import PEER_HISTORY, Inbox, PeerBook

log = logging.getLogger(__name__)

VIEW_SKIP_MARGIN_M = 0.25  # [m] beyond the stage's reach before a peer's view goes unparsed
IDLE_WAIT_S = 0.05  # [s] wake-up period without mocap frames (status, stop flag, pose age)
SCOPE_EVERY = 10  # own frames between reviews of whom we hear (config.PEER_SCOPE_LEAD_S)


@dataclass
class AgentCounters:
    ticks: int = 0
    zero_commands: int = 0
    occluded: int = 0
    no_pose: int = 0
    stale_dropped: int = 0
    peers_left: int = 0
    peers_joined: int = 0
    lockstep_timeouts: int = 0
    duplicate_frames: int = 0
    late_frames: int = 0
    untrusted_ticks: int = 0
    late_rounds: int = 0
    stale_frames: int = 0  # own mocap frames older than frame_max_age_s: zero command
    views_skipped: int = 0  # peer views not parsed: the sender stood out of reach
    views_redecoded: int = 0  # ... and parsed after all: we had moved into its reach
    scope_joined: int = 0  # peers subscribed to as they came within peer_scope_m
    scope_dropped: int = 0  # ... and dropped as they went past 2·peer_scope_m
    frame_age_max_s: float = 0.0
    tick_ms_max: float = 0.0


def warm_up(cfg: ExperimentConfig) -> float:
    """Compile (or load from numba's cache) everything an agent's tick calls; seconds taken.

    `kernels.warm` compiles the kernels for the types it tries; an agent's first real ticks
    (estimator stage, no peers yet, then peers and an obstacle) specialise a few more. Run once
    by `fiedler run` before it spawns anything, so no agent compiles at its first frame: six
    agents doing so at once on a fresh clone stalled for 8 s and released 8 s late.
    """
    t0 = time.perf_counter()
    kernels.warm()
    rid = cfg.robot_ids[0]
    params = agent_params(cfg, rid)
    state = initial_agent_state(params, seed=cfg.seed)
    stage = AgentEstimator(params, cfg.robot_ids, stage_settings(cfg), state.est)
    start = cfg.robot(rid).start
    pose = np.array([start.x, start.y, start.theta])
    peers = frozenset(cfg.robot_ids) - {rid}
    none_ids, none_xy, none_est = np.zeros(0, dtype=int), np.zeros((0, 2)), np.zeros((0, 5))
    for frame in range(2):
        est = stage.step(frame, (start.x, start.y), peers, False)
        out = agent_tick(pose, none_ids, none_xy, none_est, params, state, estimate=est)
        stage.message(frame, (start.x, start.y), 0.0, False)
        near = np.array([[start.x + 1.0, start.y]])
        out = agent_tick(pose, np.array([max(peers, default=rid)]), near, np.zeros((1, 5)),
                         params, out.state, estimate=est, obstacle_xy=near + 1.0)
    return time.perf_counter() - t0


class AgentLoop:
    """One agent: owns its publishers and runs the tick on the calling thread."""

    # (obstacles, states used, their arrays) of the last frame, reused by _peer_arrays
    _last_arrays: tuple[list[Any], list[wire.AgentState], tuple[np.ndarray, ...]] | None = None

    def __init__(
        self,
        session: zenoh.Session,
        cfg: ExperimentConfig,
        robot_id: int,
        keys: wire.KeySpace,
        *,
        clock: str = "realtime",
        stop: threading.Event,
        wall: Callable[[], float] = time.time,
        wait_recorder: bool = False,
        on_frame: Callable[[], None] | None = None,
    ) -> None:
        """on_frame: called on Zenoh's thread for every own mocap frame as it arrives (the
        process's "pose silent" line), so no second subscription to the pose is needed."""
        self.session = session
        self.cfg = cfg
        # With a recorder in the run, nothing is published before its token is seen here: the
        # token proves the recorder's subscription reached this session, so no frame is lost.
        self.wait_recorder = wait_recorder
        self._recorder_up = threading.Event()
        self.rid = robot_id
        self.keys = keys
        self.lockstep = clock == "lockstep"
        self.stop = stop
        self.wall = wall
        self.known = frozenset(cfg.robot_ids)
        cfg.robot(robot_id)  # raises ConfigError for an unknown id
        warm_up(cfg)  # the compiled tick, from the cache fiedler run filled
        self.params = agent_params(cfg, robot_id)
        self.state = initial_agent_state(self.params, seed=cfg.seed)
        self.inbox = Inbox(robot_id, self.known,
                           faults=cfg.runtime.faults)
        self.inbox.on_frame = on_frame
        self.stage = AgentEstimator(self.params, cfg.robot_ids, stage_settings(cfg),
                                    self.state.est)
        # Real time: only peers the mocap puts near are heard (docs/decisions.md §24). Lockstep
        # waits for every live peer's state of every frame, so it hears them all.
        self.scope = None if self.lockstep else cfg.runtime.peer_scope_m
        self.peer_subs: dict[int, Any] = {}  # scoped: one subscriber per peer heard
        self.rings: list[Any] = []  # real time: subscribers whose channel this thread drains
        self.seen_xy: dict[int, tuple[float, float]] = {}  # every robot's last mocap position
        self.last_scope = -math.inf  # own frame of the last review of whom we hear
        # decoded, not yet handed to the stage; with the payload when its view was skipped
        self.pending: list[tuple[wire.AgentState, bytes | None]] = []
        self.own_xy: tuple[float, float] | None = None  # at the last frame ticked
        self.health = 0
        self.rejects = wire.RejectCounter()
        self.counters = AgentCounters()
        self.peers = PeerBook()
        # Lockstep: peers whose liveliness ended but whose last states are still to be used at
        # their frames, as the simulator's agents use them (a peer done with its last frame
        # leaves before a slower agent's last tick): forgotten at the first frame they lack.
        self.leaving: set[int] = set()
        self.max_age_frames = max(1, round(cfg.runtime.neighbor_max_age_s * cfg.rate_hz))
        self.state_every = cfg.state_every
        self.seq = 0
        self.last_frame = -1
        self.last_pose_mono = -math.inf
        self.last_out: bytes | None = None  # the Output of the last frame ticked
        self.last_out_state = False  # ... it carried a state (sent on `out`, else on `cmd`)
        self.last_state: bytes | None = None  # the last AgentState sent
        self.prev_state: bytes | None = None  # the one before it
        self.last_status = -math.inf
        self.status_period = 1.0 / cfg.runtime.status_hz
        self.diag_every = max(1, round(cfg.rate_hz / cfg.runtime.diag_hz))
        self.phase = "starting"
        self._shown: tuple[Any, ...] | None = None  # the last frame's status fields (_show)
        self._shown_cmd: tuple[float, float] | None = None  # the last (v, ω) sent, or a zero
        self._declared: list[Any] = []

    # -- setup / teardown -------------------------------------------------------------------
    def declare(self) -> None:
        s, k = self.session, self.keys
        rt = zenoh.Priority.REAL_TIME
        hz, rt_cfg = self.cfg.rate_hz, self.cfg.runtime
        # One message per frame for the bridge, the peers and the recorder (wire.OUTPUT).
        self.pub_out = declare_logged_publisher(s, k.out(self.rid), rate_hz=hz, priority=rt,
                                                express=True)
        # Frames that send no state: the Output goes to a key the peers do not subscribe to,
        # so they hear one message per state_every frames (Zenoh filters at the sender).
        self.pub_cmd = declare_logged_publisher(s, k.cmd(self.rid), rate_hz=hz, priority=rt,
                                                express=True)
        self.pub_status = declare_logged_publisher(s, k.status(f"agent-{self.rid}"),
                                                   rate_hz=rt_cfg.status_hz)
        self._declared += [self.pub_out, self.pub_cmd, self.pub_status]
        # indirect=False: the Inbox callbacks (a deque append under a lock, no Zenoh calls) run
        # on Zenoh's receive thread instead of being forwarded to a helper Python thread: one
        # thread hand-over (a context switch and a GIL transfer) less per message.
        direct = zenoh.handlers.Callback
        self._declared.append(s.declare_subscriber(
            k.mocap, direct(self.inbox.on_mocap, indirect=False)))
        if self.scope is None:
            # allowed_origin REMOTE: not our own state back (each agent has its own session),
            # which was one callback and one key.peer reject per frame.
            sub = s.declare_subscriber(k.out("*"), self._peer_handler(len(self.known)),
                                       allowed_origin=zenoh.Locality.REMOTE)
            self._declared.append(sub)
            if not self.lockstep:
                self.rings.append(sub)
        else:  # every peer until the first mocap frame says who is near
            for rid in sorted(self.known - {self.rid}):
                self._hear(rid)
        self._declared.append(
            s.liveliness().declare_subscriber(
                k.alive_all("agent"), self.inbox.on_liveliness, history=True
            )
        )
        if self.wait_recorder:
            self._declared.append(s.liveliness().declare_subscriber(
                k.alive_all("recorder"), self._on_recorder, history=True))
        self.token = s.liveliness().declare_token(k.alive("agent", self.rid))

    def _peer_handler(self, peers: int) -> Any:
        """Real time: a ring channel per subscriber, drained by this thread at each frame, so
        no Python runs on Zenoh's receive thread per peer message (the agent's rx CPU fell
        from 0.36 to 0.20 ms per frame, docs/decisions.md §27); the oldest states go first
        when a peer floods. Lockstep waits for peers, so their states must wake it: callback."""
        if self.lockstep:
            return zenoh.handlers.Callback(self.inbox.on_peer_state, indirect=False)
        return zenoh.handlers.RingChannel(PEER_HISTORY * peers)

    def _hear(self, rid: int) -> None:
        """Subscribe to one peer's Outputs with states: Zenoh then sends them only here."""
        sub = self.session.declare_subscriber(self.keys.out(rid), self._peer_handler(1))
        self.peer_subs[rid] = sub
        self.rings.append(sub)

    def _drain_peers(self) -> None:
        """The peers' states queued in the ring channels since the last look."""
        take = self.inbox.on_peer_state
        for sub in self.rings:
            while (sample := sub.try_recv()) is not None:
                take(sample)

    def _rescope(self, own_xy: tuple[float, float]) -> None:
        """Hear the peers the mocap puts within reach + peer_scope_m, drop those past
        reach + 2·peer_scope_m; a dropped peer's states are forgotten, and from now on it is
        avoided where the mocap sees it (_peer_arrays), never where it last said it was."""
        assert self.scope is not None
        reach = self.stage.reach
        join, drop = peer_scope(own_xy, self.seen_xy, set(self.peer_subs),
                                self.known - {self.rid}, reach + self.scope,
                                reach + 2.0 * self.scope)
        for rid in join:
            self._hear(rid)
            self.counters.scope_joined += 1
        for rid in drop:
            sub = self.peer_subs.pop(rid)
            self.rings.remove(sub)
            self._undeclare(sub)
            self.peers.forget(rid)
            self.peers.last_xy.pop(rid, None)
            self.counters.scope_dropped += 1

    @staticmethod
    def _undeclare(ent: Any) -> None:
        try:
            ent.undeclare()
        except zenoh.ZError as err:  # pragma: no cover - session already closing
            log.debug("undeclare failed: %s", err)

    def undeclare(self) -> None:
        for sub in self.peer_subs.values():
            self._undeclare(sub)
        self.peer_subs.clear()
        self.rings.clear()
        for ent in reversed(self._declared):
            try:
                ent.undeclare()
            except zenoh.ZError as err:  # pragma: no cover - session already closing
                log.debug("undeclare failed: %s", err)
        self._declared.clear()

    # -- main loop --------------------------------------------------------------------------
    def run(self) -> None:
        """Tick on every own mocap frame until `stop` is set; then command zero."""
        self.declare()
        try:
            if self.wait_recorder:
                self._wait_for_recorder()
            if self.lockstep:
                self._wait_for_fleet()
            gen = 0
            while not self.stop.is_set():
                gen = self.inbox.wait(gen, IDLE_WAIT_S)
                self._drain_peers()
                mocap, peers, live = self.inbox.take()
                self._absorb(peers, live)
                for data, t_recv in mocap:
                    self._on_frame(data, t_recv)
                if not mocap:
                    self._check_pose_age()
                self._maybe_status()
        finally:
            self.phase = "stopped"
            # Stamped with the next frame: it is the command from now on, and it must sort
            # after the last real command in every log (same frame = same log time).
            self._publish_zero(self.last_frame + 1, math.nan)
            self._maybe_status(force=True)
            self.token.undeclare()
            self.undeclare()

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._recorder_up.set()

    def _wait_for_recorder(self) -> None:
        deadline = time.monotonic() + self.cfg.runtime.start_timeout_s
        while not self.stop.is_set() and time.monotonic() < deadline:
            if self._recorder_up.wait(IDLE_WAIT_S):
                return
        if not self.stop.is_set():
            log.warning("agent %d: no recorder seen before start", self.rid)

    def _wait_for_fleet(self) -> None:
        """Lockstep start: wait until every configured peer's token is visible."""
        deadline = time.monotonic() + self.cfg.runtime.start_timeout_s
        want = set(self.known) - {self.rid}
        gen = 0
        while not self.stop.is_set() and time.monotonic() < deadline:
            _, peers, live = self.inbox.take()
            self._absorb(peers, live)
            if want <= self.peers.alive:
                return
            gen = self.inbox.wait(gen, IDLE_WAIT_S)
        if not self.stop.is_set():
            log.warning("agent %d: peers %s not seen before start", self.rid,
                        sorted(want - self.peers.alive))

    def _absorb(self, peers: dict[int, list[bytes]], live: list[tuple[int, bool]]) -> None:
        for rid, up in live:
            if rid == self.rid:
                continue
            if up and rid not in self.peers.alive:
                self.peers.alive.add(rid)
                self.leaving.discard(rid)
                self.counters.peers_joined += 1
            elif not up and rid in self.peers.alive:
                self.peers.alive.discard(rid)
                if self.lockstep:
                    self.leaving.add(rid)
                else:
                    self._forget_peer(rid)
                self.counters.peers_left += 1
                log.info("agent %d: peer %d left", self.rid, rid)
        # A sender this far from where we stood at the last frame is out of the stage's reach
        # at the next one too (unless we moved VIEW_SKIP_MARGIN_M in between: re-decoded then),
        # so its view, most of a large fleet's message, is not parsed (issue 9).
        near = None if self.own_xy is None else \
            (*self.own_xy, self.stage.reach + VIEW_SKIP_MARGIN_M)
        for rid, payloads in peers.items():
            for out in payloads:
                data = wire.output_part(out, wire.MsgType.AGENT_STATE, self.rejects)
                if data is None:  # framing rejected (counted), or an Output without a state
                    if self.lockstep:
                        self._note_no_state(rid, out)
                    continue
                rec, reason = wire.decode(data, wire.MsgType.AGENT_STATE, rid, self.known, near)
                if rec is None:
                    self.rejects.add("agent_state", reason or "unknown")
                elif rid in self.peers.alive or rid in self.leaving:
                    assert isinstance(rec, wire.AgentState)
                    self.peers.add(rec)
                    skipped = near is not None and not rec.view and wire.state_view_count(data) > 0
                    self.counters.views_skipped += skipped
                    self.pending.append((rec, data if skipped else None))

    def _forget_peer(self, rid: int) -> None:
        self.peers.forget(rid)
        self.stage.forget(rid)

    def _heard(self) -> set[int]:
        """The peers whose states count: the live ones and, in lockstep, those leaving."""
        return self.peers.alive | self.leaving if self.leaving else self.peers.alive

    def _retire_departed(self, frame: int) -> None:
        """Lockstep: a peer that left is forgotten at the first state frame it has no state
        for (from then on it is an obstacle where it was last seen)."""
        for rid in [r for r in self.leaving if self.peers.at_frame(r, frame) is None]:
            self.leaving.discard(rid)
            self._forget_peer(rid)

    def _note_no_state(self, rid: int, out: bytes) -> None:
        """Lockstep: a peer's Output without a state on the peers' key is its word that it has
        no state for that frame (it had no pose: _accept_frame), so nobody waits for one."""
        cmd = wire.output_part(out, wire.MsgType.COMMAND)
        rec = None if cmd is None else wire.decode(cmd, wire.MsgType.COMMAND, rid, self.known)[0]
        if isinstance(rec, wire.Command) and (rid in self.peers.alive or rid in self.leaving):
            self.peers.has_none(rid, rec.frame)

    def _on_frame(self, data: bytes, t_recv: float) -> None:
        """One own mocap frame: accept it, tick on it, publish, and show it in the status."""
        rec, reason, seen = wire.mocap_frame_view(data, self.rid, self.known)
        rec = self._accept_frame(rec, reason)
        if rec is None:
            return
        n = rec.frame
        self.last_pose_mono = t_recv
        self.seen_xy.update(seen)
        if self.scope is not None and n - self.last_scope >= SCOPE_EVERY:
            self.last_scope = n
            self._rescope((rec.x, rec.y))
        stale = not self.lockstep and self._stale(rec, t_recv)
        if self.lockstep:
            self._wait_for_peers(self._state_frame(n))
            self._retire_departed(self._state_frame(n))
        ids, xy, est, age, obstacles = self._peer_arrays(n)
        out = self._tick(rec, ids, xy, est, obstacles)
        v, om = self._command(out, n, stale)
        self._publish_outputs(rec, out, v, om)
        self._show(rec, out, v, om, ids, age, obstacles, stale)

    def _accept_frame(self, rec: wire.MocapPose | None, reason: str | None
                      ) -> wire.MocapPose | None:
        """The frame to tick on, or None: rejected (`reason`), a re-sent or late frame, or
        occluded."""
        if rec is None:
            self.rejects.add("mocap", reason or "unknown")
            return None
        n = rec.frame
        if n == self.last_frame and self.last_out is not None:
            # Lockstep stall recovery: the mocap re-sent a frame; re-send our answer, and our
            # last two states: a peer still at this frame waits for the one of
            # _state_frame(n), and a lost copy of it would otherwise hold the whole run
            # (issue 7). Peers and the recorder drop the copies they already have.
            self.counters.duplicate_frames += 1
            for st in (self.prev_state, self.last_state):
                if st is not None:
                    self.pub_out.put(wire.encode_output(st))
            self._put_last_out()
            return None
        if n < self.last_frame and self.last_frame - n < 100:
            self.counters.late_frames += 1
            return None
        if rec.occluded:
            self.counters.occluded += 1
            self.phase = "occluded"
            self._no_tick(n, rec.t_capture)
            self.last_frame = n
            return None
        return rec

    def _tick(self, rec: wire.MocapPose, ids: np.ndarray, xy: np.ndarray, est: np.ndarray,
              obstacles: np.ndarray) -> Any:
        """The estimator stage and the core's tick on this frame (eq. IV.3–IV.20)."""
        n = rec.frame
        t0 = time.perf_counter()
        own_xy = (rec.x, rec.y)
        self._feed_stage(n, own_xy)
        estimate = self.stage.step(n, own_xy, frozenset(self._heard()),
                                   bool(self.state.released[0]))
        out = agent_tick(
            np.array([rec.x, rec.y, rec.theta]), ids, xy, est, self.params, self.state,
            obstacle_xy=obstacles if obstacles.shape[0] else None, estimate=estimate,
        )
        self.stage.adopt(out.est)
        self.counters.tick_ms_max = max(self.counters.tick_ms_max, 1e3 * (time.perf_counter() - t0))
        self.state = out.state
        self.counters.ticks += 1
        self.last_frame = n
        self.seq += 1
        return out

    def _command(self, out: Any, n: int, stale: bool) -> tuple[float, float]:
        """(v, ω) to send: the tick's, or zero when it is not finite or the frame is stale."""
        v, om = float(out.v), float(out.omega)
        if not (math.isfinite(v) and math.isfinite(om)):
            log.error("agent %d: non-finite command from the tick at frame %d", self.rid, n)
            v = om = 0.0
        if stale:
            v = om = 0.0
        return v, om

    def _publish_outputs(self, rec: wire.MocapPose, out: Any, v: float, om: float) -> None:
        """Command, state and (at diag_hz, or when the estimate's health changes) diagnostics."""
        n, now, diag = rec.frame, self.wall(), out.diag
        released = bool(diag.released)
        l2 = float(diag.lambda2_hat)
        est_out = tuple(np.asarray(out.est, dtype=float).reshape(5).tolist())
        health_changed = int(diag.health) != self.health
        self.health = int(diag.health)
        if not diag.trusted:
            self.counters.untrusted_ticks += 1
        self.counters.late_rounds = self.stage.late_rounds
        if not all(map(math.isfinite, est_out)):
            log.error("agent %d: non-finite estimator state at frame %d", self.rid, n)
            self._no_tick(n, rec.t_capture)
            return
        cmd = wire.encode(wire.Command(self.rid, self.seq, n, rec.t_capture, now, v, om))
        state_msg = None
        if n % self.state_every == 0:
            own_xy = (rec.x, rec.y)
            m = self.stage.message(n, own_xy, l2 if math.isfinite(l2) else 0.0, released)
            state_msg = wire.encode(wire.AgentState(
                self.rid, self.seq, n, rec.t_capture, now, rec.x, rec.y, rec.theta,
                est_out, m.lambda2_hat, released, m.round, m.round_xy,  # type: ignore[arg-type]
                m.round_est, m.prev_xy, m.prev_est, m.view,
            ))
        diag_msg = None
        # Diagnostics (JSON) at diag_hz, not every frame: they are for people and logs, and
        # encoding them was a large share of an agent's CPU per frame.
        # ...and at once when the estimate's health changes (an /events entry in the log).
        if n % self.diag_every == 0 or diag.estimator_reset or health_changed:
            body = json_clean(diag)  # a dataclass: its fields, JSON-safe
            diag_msg = self._encode_diag(
                wire.Diag(self.rid, n, body if isinstance(body, dict) else {}))
        self.last_out = wire.encode_output(cmd, state_msg, diag_msg)
        self.last_out_state = state_msg is not None
        self._put_last_out()
        if state_msg is not None:
            self.prev_state, self.last_state = self.last_state, state_msg

    def _show(self, rec: wire.MocapPose, out: Any, v: float, om: float, ids: np.ndarray,
              age: int, obstacles: np.ndarray, stale: bool) -> None:
        """The phase, and what the status reports of this frame (built only when a status is
        sent: a dict per frame was 15 µs of a 170 µs frame)."""
        diag = out.diag
        released = bool(diag.released)
        if stale:
            self.phase = "stale"
        elif released and not diag.trusted:
            self.phase = "holding"
        else:
            self.phase = "released" if released else "warm-up"
        self._shown = (rec, diag, ids, age, int(obstacles.shape[0]), self.stage.round)
        self._shown_cmd = (v, om)

    def _view(self) -> dict[str, Any]:
        """The live view of the last frame ticked, for the status."""
        if self._shown_cmd is None:
            return {}
        v, om = self._shown_cmd
        if self._shown is None:  # only zero commands so far
            return {"v": v, "omega": om}
        rec, diag, ids, age, n_obstacles, rnd = self._shown
        return {
            "frame": rec.frame, "lambda2_hat": float(diag.lambda2_hat),
            "trusted": bool(diag.trusted), "health": health_names(int(diag.health)),
            "round": rnd, "pose": [rec.x, rec.y, rec.theta], "v": v,
            "omega": om, "n_neighbors": int(diag.n_neighbors),
            "peers_used": [int(i) for i in ids], "msg_age_frames": age,
            "obstacles": n_obstacles,
            "peers_heard": len(self.peer_subs) if self.scope is not None else len(self.known) - 1,
        }

    def _stale(self, rec: wire.MocapPose, t_recv: float) -> bool:
        """Real time: never move on a frame older than runtime.frame_max_age_s (issue 10).

        Its age is the larger of the time it waited here (monotonic, since the Zenoh callback)
        and the time since the mocap published it (Unix clocks: hosts must be synchronised,
        docs/runtime.md). After a SIGSTOP/SIGCONT, or when the tick falls behind, queued frames
        are old: the tick still runs on them (the estimator stays in step) but the command is
        zero (counter `stale_frames`, largest age `frame_age_max_s`).
        """
        age = max(time.monotonic() - t_recv, self.wall() - rec.t_pub)
        self.counters.frame_age_max_s = max(self.counters.frame_age_max_s, age)
        if age <= self.cfg.runtime.frame_max_age_s:
            return False
        self.counters.stale_frames += 1
        if self.phase != "stale":
            log.warning("agent %d: mocap frame %d is %.3f s old: zero command", self.rid,
                        rec.frame, age)
        return True

    def _wait_for_peers(self, frame: int) -> None:
        """Lockstep: block until every live peer's state of `frame` is in (or it leaves)."""
        if frame < 0:
            return
        deadline = time.monotonic() + self.cfg.runtime.lockstep_timeout_s
        gen = -1
        while not self.stop.is_set():
            missing = [p for p in self.peers.alive if not self.peers.settled(p, frame)]
            if not missing:
                return
            if time.monotonic() > deadline:
                # Determinism is lost from here on: say so loudly (status counter and log).
                self.counters.lockstep_timeouts += 1
                log.error("agent %d: lockstep gave up waiting for frame %d of live peers %s",
                          self.rid, frame, missing)
                return
            gen = self.inbox.wait_for_peers(gen, len(missing), IDLE_WAIT_S)
            _, peers, live = self.inbox.take()
            self._absorb(peers, live)

    def _peer_arrays(
        self, n: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
        """Peers usable at frame n (id order) and the obstacles: last known places of the rest."""
        used: list[wire.AgentState] = []
        age = 0
        state_frame = self._state_frame(n) if self.lockstep else 0
        for rid in sorted(self._heard()):
            if self.lockstep:
                st = self.peers.at_frame(rid, state_frame)
            else:
                st = self.peers.latest(rid)
                if st is not None and n - st.frame > self.max_age_frames:
                    self.counters.stale_dropped += 1
                    st = None
            if st is None:
                continue
            used.append(st)
            age = max(age, n - st.frame)
        # Obstacles: the robots not used, where the mocap last saw them (a peer's last state
        # would be a ghost of where it stood). Scoped, that is every robot not heard; else the
        # peers once heard (a dead agent's robot, stopped by its bridge, stays avoided).
        ids = [st.robot_id for st in used]
        used_ids = {*ids, self.rid}
        cand = {*self.peers.last_xy, *self.seen_xy} if self.scope is not None \
            else set(self.peers.last_xy)
        ghosts = [self.seen_xy.get(r) or self.peers.last_xy[r] for r in sorted(cand - used_ids)]
        # The same states and obstacles as at the last frame (most frames: a peer sends a
        # state every state_every frames) give the same arrays: built once, not every frame.
        last = self._last_arrays
        if last is not None and last[0] == ghosts and len(last[1]) == len(used) \
                and all(a is b for a, b in zip(last[1], used, strict=True)):
            ids_a, xy_a, est_a, ghosts_a = last[2]
            return ids_a, xy_a, est_a, age, ghosts_a
        arrays = (
            np.array(ids, dtype=int),
            np.array([(st.x, st.y) for st in used], dtype=float).reshape(-1, 2),
            np.array([st.est for st in used], dtype=float).reshape(-1, 5),
            np.array(ghosts, dtype=float).reshape(-1, 2),
        )
        # Shared by the frames that reuse them: the core never writes its inputs (and kept
        # writeable, as the warm-up compiled the kernels for: numba types a read-only array
        # apart, and would compile again at the first frame).
        self._last_arrays = (ghosts, used, arrays)
        return arrays[0], arrays[1], arrays[2], age, arrays[3]

    def _put_last_out(self) -> None:
        """An Output with a state goes to the peers' key, one without to the bridge's only."""
        (self.pub_out if self.last_out_state else self.pub_cmd).put(self.last_out)

    def _state_frame(self, n: int) -> int:
        """The last frame before n on which states are sent: what lockstep uses at frame n."""
        return (n - 1) - (n - 1) % self.state_every

    def _feed_stage(self, n: int, own_xy: tuple[float, float]) -> None:
        """Hand the estimator stage the peer states it may use at frame n.

        Lockstep: only states of frames before n, which is what the simulator's agents have
        (a fast peer's frame-n state waits for our frame n + 1). Real time: all of them.
        """
        keep: list[tuple[wire.AgentState, bytes | None]] = []
        for st, raw in self.pending:
            if self.lockstep and st.frame >= n:
                keep.append((st, raw))
                continue
            if raw is not None and \
                    math.hypot(st.x - own_xy[0], st.y - own_xy[1]) < self.stage.reach:
                full, reason = wire.decode(raw, wire.MsgType.AGENT_STATE, st.robot_id,
                                           self.known)
                if full is None:  # its view is bad: reject it as a whole decode would have
                    self.rejects.add("agent_state", reason or "unknown")
                    continue
                assert isinstance(full, wire.AgentState)
                st = full
                self.counters.views_redecoded += 1
            self.stage.receive(st, own_xy)  # a decoded AgentState is a PeerMessage
        self.pending = keep
        self.own_xy = own_xy

    def _check_pose_age(self) -> None:
        # Lockstep: the world moves only with mocap frames, so a pause is no stale pose; a zero
        # command stamped with the next frame would be stepped instead of that frame's command.
        if self.lockstep or (self.last_frame < 0 and self.last_out is None):
            return
        age = time.monotonic() - self.last_pose_mono
        if age > self.cfg.runtime.own_pose_max_age_s and self.phase != "no-pose":
            self.counters.no_pose += 1
            self.phase = "no-pose"
            self._publish_zero(self.last_frame + 1, math.nan)

    @staticmethod
    def _encode_diag(diag: wire.Diag) -> bytes | None:
        try:
            return wire.encode(diag)
        except ValueError as err:
            log.debug("diag not published: %s", err)
            return None

    def _no_tick(self, n: int, t_capture: float) -> None:
        """Frame n gets a zero command and no state. Lockstep: on a state frame it goes to the
        peers too, as the word that no state of frame n will come, else they would wait for it
        (issue 17: section3_logdet stalled when the gate rejected two robots too close
        together); a re-sent frame re-sends it."""
        to_peers = self.lockstep and n % self.state_every == 0
        self.last_out = self._publish_zero(n, t_capture, to_peers=to_peers)
        self.last_out_state = to_peers

    def _publish_zero(self, frame: int, t_capture: float, *, to_peers: bool = False) -> bytes:
        """Command zero for `frame` (to the bridge; with to_peers, on the peers' key too)."""
        self.counters.zero_commands += 1
        self.seq += 1
        t_cap = t_capture if math.isfinite(t_capture) else self.wall()
        cmd = wire.Command(self.rid, self.seq, max(frame, 0), t_cap, self.wall(), 0.0, 0.0)
        out = wire.encode_output(wire.encode(cmd))
        (self.pub_out if to_peers else self.pub_cmd).put(out)
        self._shown_cmd = (0.0, 0.0)
        return out

    def status_body(self) -> dict[str, Any]:
        with self.inbox.cond:
            overflow, key_rejects = self.inbox.mocap_overflow, self.inbox.key_rejects
        with self.inbox.cond:
            faults = {"dropped": self.inbox.fault_drops, "delayed": self.inbox.fault_delayed}
        return json_clean({
            "role": "agent", "robot_id": self.rid, "state": self.phase,
            "estimator": self.params.kind, "faults": faults,
            "peers_alive": sorted(self.peers.alive), **self._view(),
            "counters": {**dataclasses.asdict(self.counters), "mocap_overflow": overflow},
            "rejects": {**self.rejects.as_dict(), "key.peer": key_rejects},
            "rejects_total": self.rejects.total + key_rejects,
        })

    def _maybe_status(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last_status < self.status_period:
            return
        self.last_status = now
        try:
            self.pub_status.put(wire.encode(wire.Status(f"agent-{self.rid}", self.status_body())))
        except ValueError as err:
            log.warning("status not published: %s", err)
