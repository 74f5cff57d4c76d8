"""The mocap process: any `PoseSource` → sanity gate → `<ns>/mocap` on Zenoh (one MocapFrame
per frame: every robot's pose, or its occluded record).

`MocapService.run` waits until every robot's agent and bridge are alive (and, with the `sim`
source, every true pose is in), then publishes frame after frame: for each robot either its
gated pose, or an *occluded* record (the body was not seen or was rejected by the gate), never a
made-up pose. A body whose bridge is gone stays in the world at its latest true pose. After
`max_frames` frames it reports `done` in its status and publishes nothing more (the agents
then command zero; the bridges' deadman fires).

`SimMocapSource` is the simulated VICON of the loopback world: it samples the loopback robots'
true poses (`<ns>/sim/truth/<id>`) at rate_hz with Gaussian noise, a fixed latency and
dropouts (an occlusion of `dropout_frames` frames starts with `dropout_probability` per body
and frame). In lockstep it emits frame n only once every live robot's true pose of step n is
in, which closes the loop mocap → agent → bridge → mocap deterministically.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import zenoh
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import BodySample, MocapFrame, PoseSource
from fiedler.agent.net import wire
from fiedler.agent.net.streams import declare_logged_publisher
from fiedler.mocap.sanity import GateConfig, SanityGate

log = logging.getLogger(__name__)

REPUBLISH_S = 0.25  # [s] lockstep: re-send the current frame when nothing moved this long
STALE_TRUTH_S = 0.1
"""[s] real time: a robot whose newest true pose arrived longer ago than this is not seen
(occluded) while its bridge is alive, rather than seen again where it was: a camera never
reports an old position as new. Repeating it made the gate see a robot jump when the poses
came back after a network stall and quarantine it for good (issue 17, the partition past the
lease, decisions §30)."""


class _Presence:
    """Liveliness of a role's ids, fed from a Zenoh callback (hand-over only)."""

    def __init__(self, known: frozenset[int]) -> None:
        self.known = known
        self.lock = threading.Lock()
        self.alive: set[int] = set()
        self.ever: set[int] = set()

    def on_sample(self, sample: zenoh.Sample) -> None:
        rid = wire.parse_id(str(sample.key_expr).rsplit("/", 1)[-1], self.known)
        if rid is None:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(rid)
                self.ever.add(rid)
            else:
                self.alive.discard(rid)

    def snapshot(self) -> set[int]:
        with self.lock:
            return set(self.alive)


class SimMocapSource:
    """Simulated mocap from the loopback true poses (a `PoseSource`)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.KeySpace,
        cfg: ExperimentConfig,
        *,
        lockstep: bool,
        bridges: _Presence,
    ) -> None:
        m = cfg.mocap
        self.keys = keys
        self.known = frozenset(cfg.robot_ids)
        self.subject = {r.id: r.subject for r in cfg.robots}
        self.rate = m.rate_hz or cfg.rate_hz
        self.period = 1.0 / self.rate
        self.lockstep = lockstep
        self.noise_m, self.noise_rad = m.noise_m, m.noise_rad
        self.latency = m.latency_s
        self.p_drop, self.drop_frames = m.dropout_probability, m.dropout_frames
        seed = m.seed if m.seed is not None else cfg.seed
        self.rng = np.random.default_rng([seed, 0x6D6F636170])
        self.bridges = bridges
        self.rejects = wire.RejectCounter()
        self.cond = threading.Condition()
        self._raw: dict[int, deque[bytes]] = {}
        self.raw_count = 0  # true poses in _raw (since the last _drain)
        self.raw_need = 1  # ... at which _on_truth wakes a waiting reader
        self.truth: dict[int, dict[int, wire.TruePose]] = {rid: {} for rid in self.known}
        self.latest: dict[int, wire.TruePose] = {}
        self.arrived: dict[int, float] = {}  # [s, monotonic] when latest[rid] came in
        self.stale_frames = 0  # bodies not seen (or held) because their true pose was late
        self.lost: set[int] = set()
        self.found: dict[int, Pose2D] = {}
        self.occluded_left: dict[int, int] = {rid: 0 for rid in self.known}
        self.n = 0
        self.t0: float | None = None
        self._delayed: deque[tuple[float, MocapFrame]] = deque()
        # Real time: the true poses wait in a ring channel drained at each frame (no Python on
        # Zenoh's thread per pose, decisions §27); lockstep waits for them, so they wake it.
        self.ring = not lockstep
        self.sub = session.declare_subscriber(
            f"{keys.ns}/sim/truth/*",
            zenoh.handlers.RingChannel(64 * len(self.known)) if self.ring else self._on_truth)

    def _on_truth(self, sample: zenoh.Sample) -> None:
        rid = wire.parse_id(str(sample.key_expr).rsplit("/", 1)[-1], self.known)
        data = sample.payload.to_bytes()
        with self.cond:
            if rid is None:
                self.rejects.add("true_pose", "unknown_id")
                return
            self._raw.setdefault(rid, deque(maxlen=64)).append(data)
            self.raw_count += 1
            if self.raw_count >= self.raw_need:
                self.cond.notify_all()

    def _drain(self) -> None:
        if self.ring:
            while (sample := self.sub.try_recv()) is not None:
                self._on_truth(sample)
        with self.cond:
            raw = {k: list(v) for k, v in self._raw.items()}
            for v in self._raw.values():
                v.clear()
            self.raw_count = 0
        for rid, items in raw.items():
            for data in items:
                rec, reason = wire.decode(data, wire.MsgType.TRUE_POSE, rid, self.known)
                if rec is None:
                    self.rejects.add("true_pose", reason or "unknown")
                    continue
                assert isinstance(rec, wire.TruePose)
                prev = self.latest.get(rid)
                if prev is None or rec.step >= prev.step or prev.step - rec.step > 1000:
                    self.latest[rid] = rec
                    self.arrived[rid] = time.monotonic()
                if self.lockstep:
                    book = self.truth[rid]
                    book[rec.step] = rec
                    for old in [s for s in book if s < self.n - 2]:
                        del book[old]

    def have_all_truths(self) -> bool:
        self._drain()
        return all(rid in self.latest for rid in self.known)

    def _body(self, rid: int, truth: wire.TruePose | None) -> BodySample:
        name = self.subject[rid]
        if truth is None:
            return BodySample(name, None)
        if self.occluded_left[rid] > 0:
            self.occluded_left[rid] -= 1
            return BodySample(name, None)
        if self.p_drop > 0.0 and self.rng.random() < self.p_drop:
            self.occluded_left[rid] = self.drop_frames - 1
            return BodySample(name, None)
        x, y, th = truth.x, truth.y, truth.theta
        if self.noise_m > 0.0:
            x += self.noise_m * self.rng.standard_normal()
            y += self.noise_m * self.rng.standard_normal()
        if self.noise_rad > 0.0:
            th = math.remainder(th + self.noise_rad * self.rng.standard_normal(), math.tau)
        return BodySample(name, Pose2D(x, y, th))

    @property
    def counters(self) -> dict[str, int]:
        return {"stale_truth": self.stale_frames}

    def _seen(self, rid: int) -> wire.TruePose | None:
        """Real time: the true pose the camera sees now. A late one is not seen while the
        robot's bridge is alive; a dead bridge's robot stays where it last was (it cannot
        move). A body seen again after that is re-acquired where it is (`take_found`): in the
        simulator the truth carries the robot's id, so a jump is the network's, never a label
        swap, and must not quarantine the robot for good."""
        truth = self.latest.get(rid)
        if truth is None:
            return None
        if time.monotonic() - self.arrived.get(rid, -math.inf) > STALE_TRUTH_S:
            self.stale_frames += 1
            self.lost.add(rid)
            return None if rid in self.bridges.snapshot() else truth
        if rid in self.lost:
            self.lost.discard(rid)
            self.found[rid] = Pose2D(truth.x, truth.y, truth.theta)
        return truth

    def take_found(self) -> dict[int, Pose2D]:
        """Bodies seen again after their true pose was late, and where (for the gate)."""
        found, self.found = self.found, {}
        return found

    def read(self, timeout: float) -> MocapFrame | None:
        deadline = time.monotonic() + timeout
        if self.lockstep:
            return self._read_lockstep(deadline)
        return self._read_realtime(deadline)

    def _read_lockstep(self, deadline: float) -> MocapFrame | None:
        n = self.n
        while True:
            self._drain()
            live = self.bridges.snapshot()
            missing = sum(n not in self.truth[rid] for rid in live)
            if not missing:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            # Woken by the k-th true pose for k missing ones (fewer cannot complete step n):
            # one wake-up a frame, not one a robot (docs/decisions.md §52).
            with self.cond:
                if self.raw_count < missing:
                    self.raw_need = missing
                    try:
                        self.cond.wait(min(remaining, 0.05))
                    finally:
                        self.raw_need = 1
        # A body whose bridge is gone stays in the world where it last was (a camera still
        # sees the robot): its peers keep avoiding it there.
        bodies = tuple(
            self._body(rid, self.truth[rid].get(n) if rid in live else self.latest.get(rid))
            for rid in sorted(self.known)
        )
        self.n += 1
        return MocapFrame(frame=n, t_capture=n * self.period, bodies=bodies, latency_s=0.0)

    def _read_realtime(self, deadline: float) -> MocapFrame | None:
        while True:
            now = time.time()
            if self._delayed and self._delayed[0][0] <= now:
                return self._delayed.popleft()[1]
            if self.t0 is None:
                self.t0 = now
            t_next = self.t0 + self.n * self.period
            if t_next <= now:
                if now - t_next > 5 * self.period:  # overrun: skip, do not burst
                    skipped = int((now - t_next) / self.period)
                    self.n += skipped
                    self.rejects.add("frames", "skipped")
                self._drain()
                # The latest true pose whether or not the body's bridge is alive: a robot whose
                # bridge died is still a physical body (a virtual Create keeps publishing its
                # truth, a dead loopback bridge leaves its last pose).
                bodies = tuple(self._body(rid, self._seen(rid)) for rid in sorted(self.known))
                frame = MocapFrame(
                    frame=self.n, t_capture=now, bodies=bodies, latency_s=self.latency
                )
                self.n += 1
                if self.latency <= 0.0:
                    return frame
                self._delayed.append((now + self.latency, frame))
                continue
            wake = min(t_next, self._delayed[0][0]) if self._delayed else t_next
            # `wake` is Unix time (frames are stamped with it), `deadline` monotonic: compare
            # what is left of each. Comparing the two clocks directly made every call before
            # a frame was due sleep the whole timeout (50 ms), so frames left in bursts of five.
            if wake - time.time() > deadline - time.monotonic():
                time.sleep(max(0.0, deadline - time.monotonic()))
                return None
            time.sleep(max(0.0, wake - time.time()))

    def close(self) -> None:
        try:
            self.sub.undeclare()
        except zenoh.ZError as err:  # pragma: no cover
            log.debug("undeclare failed: %s", err)


@dataclass
class MocapCounters:
    frames: int = 0
    poses: int = 0
    occluded: int = 0
    republished: int = 0
    start_timeouts: int = 0


class MocapService:
    """Publishes a PoseSource's frames, gated, as MocapPose records."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.KeySpace,
        cfg: ExperimentConfig,
        *,
        source: PoseSource | None = None,
        lockstep: bool = False,
        max_frames: int | None = None,
        stop: threading.Event,
        agents: _Presence | None = None,
        bridges: _Presence | None = None,
        wait_for: tuple[str, ...] = ("agent", "bridge"),
    ) -> None:
        self.session = session
        self.keys = keys
        self.cfg = cfg
        self.known = frozenset(cfg.robot_ids)
        self.lockstep = lockstep
        self.max_frames = max_frames
        self.stop = stop
        self.wait_for = wait_for
        self.agents = agents or _Presence(self.known)
        self.bridges = bridges or _Presence(self.known)
        # before the subscriber: with history=True its callback may run during the declare
        self._recorder_up = threading.Event()
        self._declared: list[Any] = [
            session.liveliness().declare_subscriber(
                keys.alive_all("agent"), self.agents.on_sample, history=True),
            session.liveliness().declare_subscriber(
                keys.alive_all("bridge"), self.bridges.on_sample, history=True),
            session.liveliness().declare_subscriber(
                keys.alive_all("recorder"), self._on_recorder, history=True),
        ]
        self.source: PoseSource = source or SimMocapSource(
            session, keys, cfg, lockstep=lockstep, bridges=self.bridges)
        # a source that re-acquires bodies (the simulated one) says where, once per frame
        self._take_found: Callable[[], dict[int, Pose2D]] | None = getattr(
            self.source, "take_found", None)
        self.subject_to_id = {r.subject: r.id for r in cfg.robots}
        extra: Mapping[str, Any] = cfg.mocap.model_extra or {}
        self.gate = SanityGate(
            GateConfig.from_options(extra.get("gate")).for_experiment(cfg.control.r),
            subject_to_id=self.subject_to_id,
            expected_start={r.id: Pose2D(r.start.x, r.start.y, r.start.theta)
                            for r in cfg.robots},
        )
        # One message per frame for the fleet: each receiver pays per message, not per byte
        # (docs/decisions.md §23), and a VICON frame is one datagram for every body anyway.
        self.pub = declare_logged_publisher(session, keys.mocap, rate_hz=cfg.rate_hz,
                                            priority=zenoh.Priority.REAL_TIME, express=True)
        self.pub_status = declare_logged_publisher(session, keys.status("mocap"),
                                                   rate_hz=cfg.runtime.status_hz)
        self._declared += [self.pub, self.pub_status]
        self.counters = MocapCounters()
        self.state = "waiting"
        self.last_payload: bytes | None = None
        self.last_frame = -1
        self.last_status = -math.inf
        self.status_period = 1.0 / cfg.runtime.status_hz

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._recorder_up.set()

    def _ready(self) -> bool:
        ok = True
        if "recorder" in self.wait_for:
            ok &= self._recorder_up.is_set()
        if "agent" in self.wait_for:
            ok &= self.known <= self.agents.snapshot()
        if "bridge" in self.wait_for:
            ok &= self.known <= self.bridges.snapshot()
        if isinstance(self.source, SimMocapSource):
            ok &= self.source.have_all_truths()
        return ok

    def run(self) -> None:
        self._declared.append(
            self.session.liveliness().declare_token(self.keys.alive("mocap", "0")))
        try:
            deadline = time.monotonic() + self.cfg.runtime.start_timeout_s
            while not self.stop.is_set() and not self._ready():
                if time.monotonic() > deadline:
                    self.counters.start_timeouts += 1
                    log.warning("mocap: not every agent/bridge is up; starting anyway")
                    break
                self._status()
                time.sleep(0.02)
            self.state = "running"
            last_progress = time.monotonic()
            while not self.stop.is_set():
                if self.max_frames is not None and self.counters.frames >= self.max_frames:
                    if self.state != "done":
                        self.state = "done"
                        self._status(force=True)
                    self.stop.wait(0.05)
                    self._status()
                    continue
                frame = self.source.read(0.05)
                now = time.monotonic()
                if frame is None:
                    if self.lockstep and self.last_payload is not None \
                            and now - last_progress > REPUBLISH_S:
                        self.counters.republished += 1
                        self.pub.put(self.last_payload)
                        last_progress = now
                else:
                    self._publish(frame)
                    last_progress = now
                self._status()
        finally:
            self.state = "stopped"
            self._status(force=True)
            self.source.close()
            for ent in reversed(self._declared):
                try:
                    ent.undeclare()
                except zenoh.ZError as err:  # pragma: no cover
                    log.debug("undeclare failed: %s", err)

    def _publish(self, frame: MocapFrame) -> None:
        if self._take_found is not None:
            for rid, pose in self._take_found().items():
                self.gate.reset(rid, pose)
        gated = {g.robot_id: g for g in self.gate.accept(frame)}
        t_pub = time.time()
        records = []
        for rid in sorted(self.known):
            g = gated.get(rid)
            if g is None:
                rec = wire.MocapPose(rid, frame.frame, frame.t_capture, t_pub,
                                     math.nan, math.nan, math.nan, occluded=True)
                self.counters.occluded += 1
            else:
                rec = wire.MocapPose(rid, frame.frame, g.t_capture, t_pub,
                                     g.pose.x, g.pose.y, g.pose.theta)
                self.counters.poses += 1
            records.append(wire.encode(rec))
        self.last_payload = wire.encode_mocap_frame(records)
        self.pub.put(self.last_payload)
        self.last_frame = frame.frame
        self.counters.frames += 1

    def status_body(self) -> dict[str, Any]:
        src_rejects = getattr(self.source, "rejects", None)
        src_counters = getattr(self.source, "counters", None)  # e.g. ViconUdpSource's
        return {
            "role": "mocap", "state": self.state, "frame": self.last_frame,
            "frames": self.counters.frames, "max_frames": self.max_frames,
            "counters": asdict(self.counters), "gate": dict(self.gate.counters),
            "agents_alive": sorted(self.agents.snapshot()),
            "bridges_alive": sorted(self.bridges.snapshot()),
            "rejects": src_rejects.as_dict() if src_rejects is not None else {},
            "source": dict(src_counters) if isinstance(src_counters, Mapping) else {},
        }

    def _status(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last_status < self.status_period:
            return
        self.last_status = now
        try:
            self.pub_status.put(wire.encode(wire.Status("mocap", self.status_body())))
        except (ValueError, zenoh.ZError) as err:
            log.warning("mocap: status not published: %s", err)
