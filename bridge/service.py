"""The bridge process: one robot's commands from Zenoh to its `DriveBackend`.

`BridgeService.run` (on the calling thread) subscribes to its agent's Outputs
(`<ns>/agent/<id>/out` and `.../cmd`) and `<ns>/estop`, takes the Command out of each Output (the
rest is for peers and the log: never decoded here), validates every record (rejects are counted,
never raised), and drives the backend:

* real-time clock: a fresh valid command is applied at once; when none arrived for
  `deadman_s` [s] (default 0.2) the backend is stopped (counter `deadman_trips`);
  `backend.poll()` runs at the backend's rate (the loopback integrates there);
* lockstep (loopback only): the robot advances exactly one step of dt per mocap frame n, with
  the command of frame n; a robot whose agent is gone or silent for `lockstep_timeout_s` takes
  its last command for at most round(deadman_s · rate_hz) frames, then zero;
* estop (issue 10): on its own subscriber, decoded on the Zenoh thread into a one-record slot
  (no queue that a flood of commands or garbage can fill), applied before any command of the
  same wake-up. An engaged Estop is latched (wheels stopped, commands ignored) until an
  Estop(engaged=False); with security on only the operator role may publish either. Every
  Estop the bridge holds is acknowledged on `<ns>/estop_ack/<id>` (EstopAck, echoing the
  Estop's t_pub), so its sender repeats it until every bridge has answered.

Simulation backends expose their true pose, which is published on `<ns>/sim/truth/<id>`.
On exit (stop flag) the backend is stopped and closed in `finally`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import zenoh
from fiedler.agent.core.state import Pose2D
from fiedler.agent.interfaces import BackendStatus, DriveBackend
from fiedler.agent.net import wire
from fiedler.agent.net.streams import declare_logged_publisher

log = logging.getLogger(__name__)

REPUBLISH_S = 0.1  # [s] lockstep: re-send the current true pose while nothing advances
LOCKSTEP_WAIT_S = 0.05  # [s] lockstep: the wake-up period without messages
LOCKSTEP_AHEAD = 4  # lockstep: commands kept for frames this far past the next step (the
# agent's exit zero is one frame ahead; a forged far-future frame must not grow the table)
ACK_REPEAT_S = 0.01  # [s] shortest interval between two acks of the same Estop


class SimulatedRobot(Protocol):
    """A backend with a ground truth (loopback, virtual Create): what sim/truth publishes."""

    @property
    def pose(self) -> Pose2D: ...

    applied: tuple[float, float]
    t_sim: float
    steps: int

    def step(self, v: float, omega: float, dt: float) -> None: ...


@dataclass
class BridgeCounters:
    commands: int = 0
    deadman_trips: int = 0
    estops: int = 0
    lockstep_steps: int = 0
    lockstep_timeouts: int = 0
    stale_frames: int = 0
    estop_acks: int = 0
    estop_rejects: int = 0


class BridgeService:
    def __init__(
        self,
        session: zenoh.Session,
        keys: wire.KeySpace,
        robot_id: int,
        backend: DriveBackend,
        *,
        known_ids: frozenset[int],
        deadman_s: float,
        rate_hz: float,
        poll_hz: float = 200.0,
        truth_hz: float = 100.0,
        lockstep: bool = False,
        lockstep_timeout_s: float = 10.0,
        wait_recorder: bool = False,
        status_hz: float = 4.0,
        stop: threading.Event,
    ) -> None:
        self.session = session
        self.keys = keys
        self.rid = robot_id
        self._out_keys = (keys.out(robot_id), keys.cmd(robot_id))
        self.backend = backend
        self.known = known_ids
        self.deadman_s = deadman_s
        self.dt = 1.0 / rate_hz
        self.deadman_frames = max(1, round(deadman_s * rate_hz))
        self.poll_period = 1.0 / poll_hz
        self.truth_period = 1.0 / truth_hz
        self.lockstep = lockstep
        self.lockstep_timeout_s = lockstep_timeout_s
        self.status_period = 1.0 / status_hz
        self.stop = stop
        self.sim: SimulatedRobot | None = backend if hasattr(backend, "step") else None  # type: ignore[assignment]
        if lockstep and self.sim is None:
            raise ValueError("lockstep needs a simulated backend (loopback)")
        # The loopback in real time wakes for each command and publishes its true pose then
        # (half a period old is due), else at the latest 1.2 periods after the last one (a
        # command more than 2 ms late at 100 Hz): one wake-up per frame instead of three (the
        # poll's and the truth's own timers; each wake-up costs more than the command's work,
        # issue 16). Its integration runs in fixed steps up to now at every wake-up, so the
        # wake-up rate does not change the motion.
        # Lockstep wakes for its own command (or, with its agent gone, for the mocap frame it
        # then steps on at once): nothing in it is due on a clock but the truth's re-send
        # (REPUBLISH_S) and the status, so it need not poll at poll_hz between frames
        # (decisions §52).
        self.wait_s = (self.poll_period if self.sim is None
                       else LOCKSTEP_WAIT_S if lockstep else 1.2 * self.truth_period)
        self.rejects = wire.RejectCounter()
        self.counters = BridgeCounters()
        self.cond = threading.Condition()
        self._inbox: deque[tuple[str, bytes, float]] = deque(maxlen=256)
        self._agent_alive: bool | None = None
        self._declared: list[Any] = []
        self.estop = False
        self._estop_slot: wire.Estop | None = None  # the newest valid Estop, not yet applied
        self._estop_seen = 0  # valid Estop records received (callback thread)
        self._ack_due: wire.Estop | None = None
        self._last_ack = (-math.inf, None)  # (when, (engaged, t_pub)) of the last ack sent
        self.last_cmd: wire.Command | None = None
        self.last_cmd_mono = -math.inf
        self.driving = False
        self.mocap_frame = -1  # lockstep: highest mocap frame seen for this robot
        # Lockstep: each frame's own command until its step. The agent's exit zero (stamped
        # with the frame after its last) can arrive in the same wake-up as the last command;
        # stepping with "the newest command" then drove the last step with the zero.
        self._frame_cmds: dict[int, wire.Command] = {}
        self.state = "idle"
        self.backend_status = BackendStatus(ok=True)
        self._seen = (-1, 0.0)  # lockstep: (frame, when its mocap pose was first seen)
        # Lockstep with a recorder: no step before its token is seen here, then the current
        # truth once more, so the recorder has every step from 0 (its link may come up late).
        self.wait_recorder = wait_recorder
        self._recorder_up = threading.Event()
        self._recorder_truth_sent = False

    # -- Zenoh callbacks: hand over only ------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample, mocap: bool = False) -> None:
        item = (str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())
        with self.cond:
            self._inbox.append(item)
            # Lockstep: a mocap frame is stepped on with its command, whose arrival wakes us;
            # the frame wakes us itself only while no live agent will send one (we then step
            # on at once) or when a command came first and waits for it.
            if not mocap or self._agent_alive is not True or self._frame_cmds:
                self.cond.notify_all()

    def _on_mocap(self, sample: zenoh.Sample) -> None:
        self._on_sample(sample, mocap=True)

    def _on_estop(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: decode (cheap, bounded size) and keep the newest valid Estop."""
        rec, _reason = wire.decode(sample.payload.to_bytes(), wire.MsgType.ESTOP)
        with self.cond:
            if not isinstance(rec, wire.Estop):
                self.counters.estop_rejects += 1
                return
            self._estop_seen += 1
            slot = self._estop_slot
            # an engaged Estop is never overwritten by a clear older than itself
            if slot is None or rec.t_pub >= slot.t_pub or (rec.engaged and not slot.engaged):
                self._estop_slot = rec
            self.cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self._agent_alive = sample.kind == zenoh.SampleKind.PUT
            self.cond.notify_all()

    def _on_recorder(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._recorder_up.set()
            with self.cond:
                self.cond.notify_all()

    def declare(self) -> None:
        s, k = self.session, self.keys
        self.pub_truth = declare_logged_publisher(s, k.truth(self.rid), express=True,
                                                  rate_hz=1.0 / self.truth_period)
        self.pub_status = declare_logged_publisher(s, k.status(f"bridge-{self.rid}"),
                                                   rate_hz=1.0 / self.status_period)
        self.pub_ack = s.declare_publisher(k.estop_ack(self.rid), priority=zenoh.Priority.REAL_TIME,
                                           express=True)
        self._declared += [self.pub_truth, self.pub_status, self.pub_ack]
        direct = zenoh.handlers.Callback
        # indirect=False: the hand-over (a deque append under a lock) runs on Zenoh's receive
        # thread, not on a helper Python thread of its own: one context switch less per frame.
        for key in self._out_keys:
            self._declared.append(s.declare_subscriber(
                key, direct(self._on_sample, indirect=False)))
        self._declared.append(s.declare_subscriber(
            k.estop, direct(self._on_estop, indirect=False)))
        if self.lockstep:
            self._declared.append(s.declare_subscriber(
                k.mocap, direct(self._on_mocap, indirect=False)))
        self._declared.append(
            s.liveliness().declare_subscriber(k.alive("agent", self.rid), self._on_alive,
                                              history=True)
        )
        if self.wait_recorder:
            self._declared.append(s.liveliness().declare_subscriber(
                k.alive_all("recorder"), self._on_recorder, history=True))
        self._declared.append(s.liveliness().declare_token(k.alive("bridge", self.rid)))

    def undeclare(self) -> None:
        for ent in reversed(self._declared):
            try:
                ent.undeclare()
            except zenoh.ZError as err:  # pragma: no cover
                log.debug("undeclare failed: %s", err)
        self._declared.clear()

    # -- main loop ----------------------------------------------------------------------------
    def run(self) -> None:
        self.declare()
        last_truth = last_status = -math.inf
        try:
            self._publish_truth()
            while not self.stop.is_set():
                with self.cond:
                    if not self._inbox:  # an ack held back by ACK_REPEAT_S is sent on time
                        self.cond.wait(ACK_REPEAT_S if self._ack_due else self.wait_s)
                    items = list(self._inbox)
                    self._inbox.clear()
                    estop, self._estop_slot = self._estop_slot, None
                now = time.monotonic()
                if estop is not None:
                    self._apply_estop(estop)
                self._send_ack(now)
                # The loopback integrates once per wake-up, before the commands: the old one
                # up to now, the new one from now on (a backend with hardware is read after).
                integrate_first = self.sim is not None and not self.lockstep
                if integrate_first:
                    self.backend_status = self.backend.poll()
                for key, data, t_recv in items:
                    self._handle(key, data, t_recv)
                if self.lockstep:
                    recorder_now_up = self.wait_recorder and self._recorder_up.is_set()
                    if recorder_now_up and not self._recorder_truth_sent:
                        self._publish_truth()
                        last_truth = now
                        self._recorder_truth_sent = True
                    if self._recorder_truth_sent or not self.wait_recorder:
                        self._lockstep_advance(now)
                    if now - last_truth >= REPUBLISH_S:
                        self._publish_truth()
                        last_truth = now
                else:
                    self._deadman(now)
                    if not integrate_first:
                        self.backend_status = self.backend.poll()
                    due = self.truth_period / 2 if items else self.truth_period
                    if self.sim is not None and now - last_truth >= due:
                        self._publish_truth()
                        last_truth = now
                if now - last_status >= self.status_period:
                    self._publish_status()
                    last_status = now
        finally:
            self.state = "stopped"
            try:
                self.backend.stop()
            finally:
                self.backend.close()
                self._publish_status()
                self.undeclare()

    def _apply_estop(self, rec: wire.Estop) -> None:
        if rec.engaged:
            if not self.estop:
                self.counters.estops += 1
                log.warning("bridge %d: emergency stop (latched)", self.rid)
            self.backend.stop()
            self.driving = False
            self.state = "estop"
        elif self.estop:
            log.warning("bridge %d: emergency stop cleared", self.rid)
            self.state = "idle"
        self.estop = rec.engaged
        self._ack_due = rec

    def _send_ack(self, now: float) -> None:
        """Acknowledge the Estop just applied; a repetition of the same one at most every
        ACK_REPEAT_S (the sender repeats until it hears the ack; acks may be lost too)."""
        rec = self._ack_due
        if rec is None:
            return
        ident = (rec.engaged, rec.t_pub)
        if ident == self._last_ack[1] and now - self._last_ack[0] < ACK_REPEAT_S:
            return
        self._ack_due = None
        self._last_ack = (now, ident)
        try:
            self.pub_ack.put(wire.encode(
                wire.EstopAck(self.rid, rec.engaged, rec.t_pub, time.time())))
            self.counters.estop_acks += 1
        except (ValueError, zenoh.ZError) as err:
            log.error("bridge %d: estop ack not sent: %s", self.rid, err)

    def _handle(self, key: str, data: bytes, t_recv: float) -> None:
        rec: wire.Record | None
        if key in self._out_keys:
            rec = self._command_of(data)
        elif key == self.keys.mocap:  # lockstep: which frame is out (our own entry only)
            rec, reason = wire.mocap_frame_pose(data, self.rid, self.known)
            if rec is None:
                self.rejects.add("mocap", reason or "unknown")
        else:
            rec = wire.decode_sample(self.keys, key, data, self.known, self.rejects)
        if isinstance(rec, wire.Command):
            self.counters.commands += 1
            if self.lockstep and self.sim is not None \
                    and 0 <= rec.frame - self.sim.steps < LOCKSTEP_AHEAD:
                self._frame_cmds[rec.frame] = rec  # its own frame's, in whatever order
            if self.last_cmd is not None and rec.frame < self.last_cmd.frame \
                    and self.last_cmd.frame - rec.frame < 100:
                self.counters.stale_frames += 1  # out of order: keep the newer one
                return
            self.last_cmd = rec
            self.last_cmd_mono = t_recv
            if not self.lockstep and not self.estop:
                self.backend.drive(rec.v, rec.omega)
                self.driving = rec.v != 0.0 or rec.omega != 0.0
                self.state = "driving" if self.driving else "zero"
        elif isinstance(rec, wire.MocapPose):
            self.mocap_frame = max(self.mocap_frame, rec.frame)

    def _command_of(self, data: bytes) -> wire.Command | None:
        """The Command part of an agent Output (None: it carries none, or it is rejected)."""
        part = wire.output_part(data, wire.MsgType.COMMAND, self.rejects)
        if part is None:
            return None
        rec, reason = wire.decode(part, wire.MsgType.COMMAND, self.rid, self.known)
        if rec is None:
            self.rejects.add("command", reason or "unknown")
        return rec  # type: ignore[return-value]

    def _deadman(self, now: float) -> None:
        if self.estop:
            return
        if now - self.last_cmd_mono > self.deadman_s and self.state != "deadman" \
                and self.last_cmd is not None:
            self.counters.deadman_trips += 1
            log.warning("bridge %d: deadman (no command for %.3f s)", self.rid, self.deadman_s)
            self.backend.stop()
            self.driving = False
            self.state = "deadman"

    def _lockstep_advance(self, now: float) -> None:
        """Advance one step per mocap frame whose command is in (or given up on)."""
        assert self.sim is not None
        while True:
            n = self.sim.steps  # the true pose published is that of frame n
            if self.mocap_frame < n:
                return  # frame n not out yet
            own = self._frame_cmds.pop(n, None)
            if own is not None:
                v, om = own.v, own.omega
            else:
                cmd = self.last_cmd
                with self.cond:
                    agent_alive = self._agent_alive
                waited = now - self._frame_seen_mono(n, now)
                if agent_alive and waited < self.lockstep_timeout_s:
                    return  # wait for the command of frame n
                if agent_alive:
                    self.counters.lockstep_timeouts += 1
                last = cmd.frame if cmd is not None else -10**9
                if cmd is not None and n - last <= self.deadman_frames:
                    v, om = cmd.v, cmd.omega
                else:
                    if self.state != "deadman":
                        self.counters.deadman_trips += 1
                        self.state = "deadman"
                    v = om = 0.0
            if self.estop:
                v = om = 0.0
            self.sim.step(v, om, self.dt)
            self.counters.lockstep_steps += 1
            self.driving = v != 0.0 or om != 0.0
            if self.state != "deadman" or self.driving:
                self.state = "estop" if self.estop else ("driving" if self.driving else "zero")
            self._publish_truth()

    def _frame_seen_mono(self, n: int, now: float) -> float:
        if self._seen[0] != n:
            self._seen = (n, now)
        return self._seen[1]

    def _publish_truth(self) -> None:
        if self.sim is None:
            return
        p = self.sim.pose
        v, om = self.sim.applied
        rec = wire.TruePose(self.rid, self.sim.steps, self.sim.t_sim, p.x, p.y, p.theta, v, om)
        try:
            self.pub_truth.put(wire.encode(rec))
        except ValueError as err:
            log.error("bridge %d: true pose not published: %s", self.rid, err)

    def status_body(self) -> dict[str, Any]:
        b = self.backend_status
        return {
            "role": "bridge", "robot_id": self.rid, "state": self.state, "estop": self.estop,
            "last_cmd": None if self.last_cmd is None else
            {"v": self.last_cmd.v, "omega": self.last_cmd.omega, "frame": self.last_cmd.frame},
            "applied": list(self.sim.applied) if self.sim is not None else None,
            "backend": {"ok": b.ok, "mode": b.mode, "reason": b.reason,
                        "battery_v": b.battery_v, "counters": dict(b.counters)},
            "counters": asdict(self.counters), "rejects": self.rejects.as_dict(),
            "rejects_total": self.rejects.total,
        }

    def _publish_status(self) -> None:
        try:
            self.pub_status.put(
                wire.encode(wire.Status(f"bridge-{self.rid}", self.status_body()))
            )
        except (ValueError, zenoh.ZError) as err:
            log.warning("bridge %d: status not published: %s", self.rid, err)
