"""The `record` process: the whole fleet namespace into one MCAP file.

Same layout as `fiedler simulate` (agent.log.writer.LogWriter), source "run", plus the true λ2
computed from the true poses when the backends publish them, else from the mocap poses
(`/fleet/connectivity`): when the first record of mocap frame
n + 1 arrives, frame n is complete and λ2, det M and d_min of the poses of frame n are logged
(an occluded robot keeps its last mocap pose; before its first pose it is left out).

Time base: every frame-stamped record (mocap pose, agent state, command, diagnostics, true
pose) is logged at t = (frame − frame₀)·dt, frame₀ being the first mocap frame seen, so a
lockstep log lines up with a simulator log tick by tick. Status records and liveliness events
are logged at the experiment time of the latest mocap frame.

Zenoh callbacks only append raw samples to a bounded deque; the recorder thread decodes,
validates (rejects counted) and writes. The writer's small chunks mean a killed recorder leaves
a file readable up to its last chunk; SIGINT/SIGTERM finalize it (summary and footer).
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from fiedler.agent.config import ExperimentConfig
from fiedler.agent.core.health import health_event
from fiedler.agent.log.writer import LogWriter, log_ns
from fiedler.agent.net import wire
from fiedler.agent.net.streams import (
    StreamBook,
    declare_logged_publisher,
    declare_recovering_subscriber,
    expected_keys,
)

log = logging.getLogger(__name__)

QUEUE_MAX = 10_000  # liveliness events buffered (joins and leaves: a handful per process)
RING_CAPACITY = 8_000
"""[samples] waiting between Zenoh's receive threads and the writer: ≈ 3 s of a 6-robot fleet
at 100 Hz. With Zenoh's receive limit (transport.MAX_MESSAGE_BYTES) the ring holds at most
RING_CAPACITY × 64 KiB whatever arrives, and only payloads of at most MAX_SAMPLE_BYTES are
copied out: the recorder's memory stays bounded. When the ring is full its oldest sample goes:
Zenoh never waits on the recorder, and the gap shows in the sequence numbers."""
DRAIN_BATCH = 2000
IDLE_SLEEP_S = 0.1
"""[s] the writer's nap when nothing waits: samples gather meanwhile and are written in one pass.
Every wake-up costs this machine 44–110 µs of CPU (bench/wakeup.py), and a pass that starts on
caches the fleet has emptied costs more per record than one that runs on: at 2 ms the recorder
woke ~5 times a frame and its Python thread cost 1.7–1.9 ms a frame, at 20 ms 1.4–1.6 ms, at
100 ms 10 % less again (bench/cost.py, interleaved; docs/decisions.md §46, §53). The rings hold
seconds of samples."""
LIVE_SLEEP_S = 0.02
"""[s] the nap while a live view is served: its viewers see 50 updates a second, not 10."""
STOP_DRAIN_S = 0.5
"""[s] the recorder keeps draining after the stop request (recoveries in flight)."""
STOP_QUIET_S = 0.1
"""[s] ...unless every other process's liveliness token is gone (`fiedler run` stops the
recorder last) and nothing arrived for this long: then nothing is left in flight, as every
publisher, and with it every cache a recovery could come from, has closed its session."""
STOP_DRAIN_MAX_S = 3.0
"""[s] after the stop request the log is closed even if samples keep coming."""


DUPLICATE_WINDOW = 1000
"""[records per robot and kind] how far back a re-sent record is still known as logged"""


class RecentMarks:
    """The last `size` marks (frames, steps) logged for one robot and kind."""

    def __init__(self, size: int) -> None:
        self._order: deque[Any] = deque()
        self._set: set[Any] = set()
        self._size = size

    def add(self, mark: Any) -> bool:
        """True when `mark` is new (and is now remembered), False when it was logged."""
        if mark in self._set:
            return False
        self._set.add(mark)
        self._order.append(mark)
        if len(self._order) > self._size:
            self._set.discard(self._order.popleft())
        return True


def fleet_connectivity(
    poses: dict[int, tuple[float, float]], rho1: float, rho2: float
) -> tuple[float, float, float, tuple[int, int] | None]:
    """(λ2, det M, d_min [m], closest pair) of the given positions (ids ascending): the
    simulator's compiled `fleet_metrics`, so a run's log and simulate's count alike (and
    20× faster than the numpy graph functions at six robots: 9 against 197 µs a frame)."""
    # numba is imported here, in the recorder, not at module import: `fiedler run` preloads
    # this module before it forks the mocap and the bridges, which would then carry numba.
    from fiedler.agent.sim.simulator import fleet_metrics

    ids = sorted(poses)
    if len(ids) < 2:
        return math.nan, math.nan, math.nan, None
    m = fleet_metrics(np.array([poses[i] for i in ids], dtype=float), ids, rho1, rho2)
    return m.lambda2, m.det_m, m.d_min, m.d_min_pair


def warm_connectivity() -> None:
    """Load fleet_connectivity's kernels (numba's cache) before the first frame needs them."""
    fleet_connectivity({1: (0.0, 0.0), 2: (1.0, 0.0), 3: (0.0, 1.0)}, 0.7, 2.3)


class Recorder:
    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.KeySpace,
        cfg: ExperimentConfig,
        out: Path,
        *,
        stop: threading.Event,
        lockstep: bool = False,
        live: Any = None,
    ) -> None:
        self.live = live  # agent.live.LiveView: every message written is also served live
        self.lockstep = lockstep
        self.last_logged: dict[tuple[str, int], Any] = {}
        self.recent: dict[tuple[str, int], RecentMarks] = {}
        self.unseen: Counter[int] = Counter()  # robot → mocap frames logged with it occluded
        self.before_t0: Counter[int] = Counter()  # robot → mocap records older than frame 0
        self.session = session
        self.keys = keys
        self.cfg = cfg
        self.out = out
        self.stop = stop
        self.known = frozenset(cfg.robot_ids)
        self.dt = cfg.dt
        self.rejects = wire.RejectCounter()
        self.cond = threading.Condition()
        self._q: deque[tuple[str, bytes, bool, bool]] = deque(maxlen=QUEUE_MAX)
        self.overflow = 0
        self.streams = StreamBook()
        self.frame0: int | None = None
        self.cur_frame: int | None = None
        self.frame_poses: dict[int, tuple[float, float]] = {}
        self.last_pose: dict[int, tuple[float, float]] = {}
        # true poses (simulation backends): robot → {step: (x, y)}, the last few steps
        self.truth_xy: dict[int, dict[int, tuple[float, float]]] = {}
        self.counts: dict[str, int] = {}
        self.last_status = -math.inf
        self.health: dict[int, int] = {}  # last estimate-health bits per robot (events)
        self.joined: set[str] = set()  # "<role>/<id>" of every liveliness token seen
        self.alive: set[str] = set()  # ... of those still declared, the recorder's own aside
        # in a drain pass: its mocap poses (log ns, id, x, y, θ), written at its end
        self._mocap_due: list[tuple[int, int, float, float, float]] | None = None

    def _on_alive(self, sample: zenoh.Sample) -> None:
        item = (str(sample.key_expr), b"", True, sample.kind == zenoh.SampleKind.PUT)
        with self.cond:
            self._q.append(item)
            self.cond.notify()

    def t_of(self, frame: int) -> float:
        if self.frame0 is None:
            return 0.0
        return max(0, frame - self.frame0) * self.dt

    @property
    def t_now(self) -> float:
        return self.t_of(self.cur_frame) if self.cur_frame is not None else 0.0

    def run(self) -> None:
        """Record until stopped; the file is finalized before anything Zenoh may hold up.

        The subscribers hand samples over through ring channels, which drop the oldest when
        full, never FIFO channels, which make Zenoh wait: only this thread empties them, so a
        full FIFO made this thread's own Zenoh calls wait for itself (a status put, declaring a
        listener once a flood had filled them; issue 17: the README run lost its footer). A
        recorder that falls behind for longer than a ring holds loses the oldest samples, and
        the sequence numbers name them as missing in the completeness record.
        """
        s, k = self.session, self.keys
        # Remote only: the recorder writes its own status into the log itself.
        pub_status = declare_logged_publisher(s, k.status("recorder"),
                                              rate_hz=self.cfg.runtime.status_hz,
                                              allowed_destination=zenoh.Locality.REMOTE)
        sub = declare_recovering_subscriber(s, k.all, zenoh.handlers.RingChannel(RING_CAPACITY))
        # A plain subscription beside it only counts: what it lacks and `sub` has was recovered.
        direct = s.declare_subscriber(k.all, zenoh.handlers.RingChannel(RING_CAPACITY))
        declared: list[Any] = [
            pub_status,
            direct,
            sub,
            sub.sample_miss_listener(self.streams.on_miss),
            s.liveliness().declare_subscriber(f"{k.ns}/alive/**", self._on_alive, history=True),
        ]
        warm_connectivity()
        try:
            with LogWriter(self.out, self.cfg, source="run", live=self.live) as writer:
                declared.append(s.liveliness().declare_token(k.alive("recorder", "0")))
                self._record(writer, sub, direct, pub_status)
                self._finish_frame(writer)
                writer.event(self.t_now, "stop", "recorder finalized the log")
                # the streams the config's fleet owes, so one never heard is in the record too
                due = expected_keys(self.keys, self.known, self.streams.heard(), self.joined)
                summary = self.streams.summary(self.keys, self.known, expect=due)
                # a frame that saw a robot unseen is recorded but holds no pose of it: the
                # count is what tells that apart from a lost pose
                for name, counts in (("mocap_unseen", self.unseen),
                                     ("mocap_before_t0", self.before_t0)):
                    summary[name] = {str(r): n for r, n in sorted(counts.items())}
                writer.completeness(summary)
        finally:
            for ent in reversed(declared):
                try:
                    ent.undeclare()
                except zenoh.ZError as err:  # pragma: no cover
                    log.debug("undeclare failed: %s", err)
        log.info("recorder: %s finalized (%s)", self.out, self.counts)

    def _record(self, writer: LogWriter, sub: Any, direct: Any, pub_status: Any) -> None:
        """Write what arrives until the stop, then what is still in flight (recoveries too)."""
        stop_at: float | None = None
        last_in = time.monotonic()
        while True:
            with self.cond:
                events = list(self._q)
                self._q.clear()
            for key, data, is_alive, put in events:
                self._write(writer, key, data, is_alive, put)
            n = self._drain(writer, sub)
            self._count_direct(direct)
            now = time.monotonic()
            # at status_hz like every process: at a fixed 2 Hz the recorder had half their
            # margin under `fiedler run`'s silence alarm, which fired in passing runs (issue 18)
            if now - self.last_status > 1.0 / self.cfg.runtime.status_hz:
                self.last_status = now
                payload = wire.encode(wire.Status("recorder", self.status_body()))
                pub_status.put(payload)
                self._write_or_count(writer, self.keys.status("recorder"), payload, True)
            if n or events:
                last_in = now
            if self.stop.is_set():
                stop_at = stop_at or now
                if now - stop_at >= STOP_DRAIN_S and n < DRAIN_BATCH:
                    return
                if not self.alive and self.joined and now - last_in >= STOP_QUIET_S:
                    return  # every publisher gone, nothing in flight: no need to wait on
                if now - stop_at >= STOP_DRAIN_MAX_S:  # a flood never lets up
                    log.warning("recorder: still receiving %.0f s after the stop; "
                                "closing the log", STOP_DRAIN_MAX_S)
                    return
            if not n and not events:
                time.sleep(IDLE_SLEEP_S if self.live is None else LIVE_SLEEP_S)

    def _drain(self, writer: LogWriter, sub: Any) -> int:
        """Write up to DRAIN_BATCH samples waiting in the ring, as one pass; how many were
        taken."""
        n = 0
        items: list[tuple[str, bytes]] = []
        while n < DRAIN_BATCH:
            sample = sub.try_recv()
            if sample is None:
                break
            n += 1
            key = str(sample.key_expr)
            size = len(sample.payload)
            if size > wire.MAX_SAMPLE_BYTES:  # never copied: a flood of these costs no memory
                self.rejects.add("sample", "oversized")
                continue
            if sample.kind == zenoh.SampleKind.PUT:  # a DELETE is counted, never written
                info = sample.source_info
                self.streams.seen(key, None if info is None else info.source_sn)
                items.append((key, sample.payload.to_bytes()))
        self._write_pass(writer, items)
        return n

    def _write_pass(self, w: LogWriter, items: list[tuple[str, bytes]]) -> None:
        """Write a pass's samples in arrival order; the poses are encoded together at its end.

        A pose is ~6 µs written alone, and a true pose ~18 µs from sample to file, most of it
        per call. Here the true poses are decoded at once (`wire.truth_rows`), each row then
        takes `_write_record`'s steps in its place in the pass, and every pose of the pass is
        encoded column by column (`LogWriter.poses`). Each channel gets the messages, in the
        order, that one sample at a time gives (tests/test_recorder_pass.py)."""
        rows = self._truth_rows(items)
        self._mocap_due = mocap_due = []
        truth_due: list[tuple[int, int, float, float, float]] = []
        try:
            for i, (key, data) in enumerate(items):
                row = rows.get(i) if rows else None
                if row is None:
                    self._write_or_count(w, key, data, True)
                else:
                    self._true_row(row, truth_due)
        finally:
            self._mocap_due = None
            w.poses(mocap_due, truth=False)
            w.poses(truth_due, truth=True)

    def _truth_rows(self, items: list[tuple[str, bytes]]) -> dict[int, tuple]:
        """{index in items: TruePose fields} of the pass's true poses that decode accepts."""
        at, data, ids = [], [], []
        for i, (key, payload) in enumerate(items):
            mtype, chunk = self.keys.classify(key)
            if mtype is wire.MsgType.TRUE_POSE:
                rid = wire.parse_id(chunk, self.known)
                if rid is not None:
                    at.append(i)
                    data.append(payload)
                    ids.append(rid)
        if not at:
            return {}
        rows = wire.truth_rows(data, ids, self.known)
        return {i: r for i, r in zip(at, rows, strict=True) if r is not None}

    def _true_row(self, row: tuple, due: list[tuple[int, int, float, float, float]]) -> None:
        """`_write_record` of the TruePose `row` (wire.truth_rows), its pose left in `due`."""
        rid, step, _t_sim, x, y, th, _v, _om = row
        if not self._new_mark(("truth", rid), step):
            self._count("duplicate")
            return
        self._keep_truth(rid, step, x, y)
        if self.lockstep:
            t = step * self.dt
        elif self.frame0 is None:
            return  # nothing frame-stamped before the first mocap frame
        else:
            t = self.t_now
        try:
            due.append((log_ns(t), rid, x, y, th))
        except (ValueError, OverflowError):
            self.rejects.add("sample", "unwritable")
            return
        self._count("TruePose")

    def _write_or_count(self, w: LogWriter, key: str, data: bytes, put: bool) -> None:
        """A record the log cannot hold (a valid record with a stamp the file format cannot
        express) is counted and skipped: one bad packet must not cost the whole log."""
        try:
            self._write(w, key, data, False, put)
        except (struct.error, OverflowError, ValueError) as err:
            self.rejects.add("sample", "unwritable")
            log.debug("record on %s not written: %s", key, err)

    def _count_direct(self, direct: Any) -> None:
        for _ in range(2 * DRAIN_BATCH):
            sample = direct.try_recv()
            if sample is None:
                return
            if sample.kind == zenoh.SampleKind.PUT:
                self.streams.direct(str(sample.key_expr))

    def status_body(self) -> dict[str, Any]:
        return {"role": "recorder", "state": "stopping" if self.stop.is_set() else "recording",
                "out": str(self.out), "frame": self.cur_frame, "counts": dict(self.counts),
                "overflow": self.overflow, "streams": self.streams.totals(),
                "rejects": self.rejects.as_dict(), "rejects_total": self.rejects.total}

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _write(self, w: LogWriter, key: str, data: bytes, is_alive: bool, put: bool) -> None:
        if is_alive:
            _, chunk = self.keys.classify(key)
            if chunk is not None:
                role, _, ident = chunk.partition("/")
                if put:
                    self.joined.add(chunk)
                    if role != "recorder":
                        self.alive.add(chunk)
                else:
                    self.alive.discard(chunk)
                rid = wire.parse_id(ident, self.known)
                kind = "join" if put else "leave"
                w.event(self.t_now, kind, f"{role} {ident} {'joined' if put else 'left'}", rid)
                self._count(f"event.{kind}")
            return
        if not put:
            return
        # no views: the log holds none, and parsing them was a tenth of the recorder's CPU
        for rec in wire.decode_samples(self.keys, key, data, self.known, self.rejects,
                                       views=False):
            self._write_record(w, rec)

    def _write_record(self, w: LogWriter, rec: wire.Record) -> None:
        if self._duplicate(rec):
            self._count("duplicate")
            return
        if isinstance(rec, wire.TruePose):
            self._keep_truth(rec.robot_id, rec.step, rec.x, rec.y)
        if isinstance(rec, wire.MocapPose):
            self._on_mocap(w, rec)
        elif isinstance(rec, wire.TruePose) and self.lockstep:
            w.pose(rec.step * self.dt, rec.robot_id, rec.x, rec.y, rec.theta, truth=True)
        elif self.frame0 is None:
            if isinstance(rec, wire.Status):
                w.status(0.0, rec.process, rec.body)
            return  # nothing frame-stamped before the first mocap frame
        elif isinstance(rec, wire.AgentState):
            w.estimator(self.t_of(rec.frame), rec.robot_id, rec.est, rec.lambda2_hat,
                        rec.released)
        elif isinstance(rec, wire.Command):
            w.command(self.t_of(rec.frame), rec.robot_id, rec.v, rec.omega)
        elif isinstance(rec, wire.Diag):
            w.diagnostics(self.t_of(rec.frame), rec.robot_id, rec.body)
            bits = rec.body.get("health")
            if isinstance(bits, int):
                msg = health_event(self.health.get(rec.robot_id, 0), bits)
                self.health[rec.robot_id] = bits
                if msg is not None:
                    w.event(self.t_of(rec.frame), "estimate", msg, rec.robot_id)
        elif isinstance(rec, wire.TruePose):
            w.pose(self.t_now, rec.robot_id, rec.x, rec.y, rec.theta, truth=True)
        elif isinstance(rec, wire.Status):
            w.status(self.t_now, rec.process, rec.body)
        elif isinstance(rec, wire.Estop):
            w.event(self.t_now, "estop", "engaged" if rec.engaged else "released")
        elif isinstance(rec, wire.EstopAck) \
                and self.last_logged.get(("ack", rec.robot_id)) != rec.estop_t_pub:
            self.last_logged[("ack", rec.robot_id)] = rec.estop_t_pub  # once per Estop
            w.event(self.t_now, "estop_ack", f"bridge {rec.robot_id} holds the estop "
                    f"{'engaged' if rec.engaged else 'cleared'}", rec.robot_id)
        self._count(type(rec).__name__)

    def _duplicate(self, rec: wire.Record) -> bool:
        """Lockstep stall recovery re-sends records: log each (robot, frame) once. A record
        that merely comes late (zenoh-ext delivers a recovered sample after newer ones) is no
        duplicate and is logged: the stream accounting counted it as recorded."""
        if isinstance(rec, wire.TruePose):
            key, mark = ("truth", rec.robot_id), rec.step
        elif isinstance(rec, wire.MocapPose | wire.AgentState | wire.Diag):
            key, mark = (type(rec).__name__, rec.robot_id), rec.frame
        elif isinstance(rec, wire.Command):
            key, mark = ("cmd", rec.robot_id), (rec.frame, rec.v, rec.omega)
            if self.last_logged.get(key) == mark:
                return True
            self.last_logged[key] = mark
            return False
        else:
            return False
        return not self._new_mark(key, mark)

    def _new_mark(self, key: tuple[str, int], mark: Any) -> bool:
        """True when `mark` was not logged yet for `key` (robot and kind); now it is."""
        seen = self.recent.get(key)
        if seen is None:
            seen = self.recent[key] = RecentMarks(DUPLICATE_WINDOW)
        return seen.add(mark)

    def _keep_truth(self, rid: int, step: int, x: float, y: float) -> None:
        """The last 16 steps' true positions of robot `rid`, for the safety checks."""
        book = self.truth_xy.setdefault(rid, {})
        book[step] = (x, y)
        if len(book) > 16:
            del book[min(book)]

    def _on_mocap(self, w: LogWriter, rec: wire.MocapPose) -> None:
        if self.frame0 is None:
            self.frame0 = rec.frame
            self.cur_frame = rec.frame
            # t = 0 in wall-clock time: real time stamps capture in Unix time, lockstep in
            # experiment time (then its publication time is the wall clock).
            real = rec.t_capture > 1e9
            w.time_zero(rec.t_capture if real else rec.t_pub,
                        "capture time of frame 0" if real else "publication time of frame 0")
        assert self.cur_frame is not None
        if rec.frame < self.frame0:  # older than t = 0 (a recovered first frame, late)
            self.before_t0[rec.robot_id] += 1
            return
        if rec.frame > self.cur_frame:
            self._finish_frame(w)
            self.cur_frame = rec.frame
        elif rec.frame < self.cur_frame:
            self._count("mocap_late")
        t = self.t_of(rec.frame)
        if rec.occluded:
            self.unseen[rec.robot_id] += 1
        else:
            if self._mocap_due is None:
                w.pose(t, rec.robot_id, rec.x, rec.y, rec.theta)
            else:  # in a pass: written at its end (raises here what pose would)
                self._mocap_due.append((log_ns(t), rec.robot_id, rec.x, rec.y, rec.theta))
            if rec.frame == self.cur_frame:
                self.frame_poses[rec.robot_id] = (rec.x, rec.y)

    def _truest_poses(self) -> dict[int, tuple[float, float]]:
        """The safety checks use the truest pose the log has: the true poses when every robot
        has one (lockstep: of step = this frame; real time: the latest), else the mocap's. A
        robot whose bridge died still has a body: its truth (virtual Create) or its last one."""
        if len(self.truth_xy) < len(self.cfg.robots):
            return self.last_pose
        if self.lockstep:
            n = self.cur_frame
            at = {rid: book.get(n) for rid, book in self.truth_xy.items()}  # type: ignore[arg-type]
            if all(v is not None for v in at.values()):
                return at  # type: ignore[return-value]
            return self.last_pose
        return {rid: book[max(book)] for rid, book in self.truth_xy.items()}

    def _finish_frame(self, w: LogWriter) -> None:
        if self.cur_frame is None or not self.frame_poses:
            return
        self.last_pose.update(self.frame_poses)
        self.frame_poses = {}
        if len(self.last_pose) < len(self.cfg.robots):
            return  # λ2 of a subset of the fleet would be a wrong number, not a partial one
        c = self.cfg.control
        poses = self._truest_poses()
        lam2, det_m, d_min, pair = fleet_connectivity(poses, c.rho1, c.rho2)
        w.fleet(self.t_of(self.cur_frame), lam2, det_m, d_min, pair, positions=poses)
