"""The operator's emergency stop: an Estop that always lands (issue 10).

`EstopSender.send(engaged)` publishes one Estop (its identity: its t_pub) on `<ns>/estop` at
REAL_TIME priority with congestion control BLOCK (never dropped at the sender, express: no
batching), and repeats it every `period_s` until every bridge it waits for has answered with an
EstopAck echoing that t_pub on `<ns>/estop_ack/<id>`, or until `timeout_s`. The bridges latch
an engaged Estop until a clear (bridge/service.py), so a repetition is harmless; their estop
subscriber has a one-record slot of its own, so no flood of other traffic can push it out.

Used by `fiedler estop` and by `fiedler run` (a dead bridge estops the fleet).
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass, field

import zenoh
from fiedler.agent.net import wire

PERIOD_S = 0.02  # [s] repetition period until acknowledged
TIMEOUT_S = 2.0  # [s] give up (and say who did not answer) after this


@dataclass(frozen=True)
class EstopResult:
    engaged: bool
    acked: dict[int, float]  # robot id → seconds from the first send to its ack
    missing: tuple[int, ...]  # bridges that never answered within the timeout
    sends: int  # how many times the Estop went out

    @property
    def landed(self) -> bool:
        return not self.missing

    def describe(self) -> str:
        what = "engaged" if self.engaged else "cleared"
        if self.landed:
            worst = max(self.acked.values(), default=0.0)
            return (f"estop {what}: acknowledged by bridges {sorted(self.acked)} within "
                    f"{1e3 * worst:.0f} ms ({self.sends} sends)")
        return (f"estop {what}: NOT acknowledged by bridges {list(self.missing)} "
                f"(acked: {sorted(self.acked)}; {self.sends} sends)")


@dataclass
class _Acks:
    cond: threading.Condition = field(default_factory=threading.Condition)
    latest: dict[int, wire.EstopAck] = field(default_factory=dict)


class EstopSender:
    """Owns the estop publisher and the ack subscriber of one session."""

    def __init__(self, session: zenoh.Session, keys: wire.KeySpace,
                 robot_ids: frozenset[int] | set[int]) -> None:
        self.keys = keys
        self.ids = frozenset(robot_ids)
        self.acks = _Acks()
        self.pub = session.declare_publisher(
            keys.estop, priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self.sub = session.declare_subscriber(
            f"{keys.ns}/estop_ack/*", zenoh.handlers.Callback(self._on_ack, indirect=False))

    def _on_ack(self, sample: zenoh.Sample) -> None:
        rid = wire.parse_id(str(sample.key_expr).rsplit("/", 1)[-1], self.ids)
        if rid is None:
            return
        rec, _ = wire.decode(sample.payload.to_bytes(), wire.MsgType.ESTOP_ACK, rid, self.ids)
        if isinstance(rec, wire.EstopAck):
            with self.acks.cond:
                self.acks.latest[rid] = rec
                self.acks.cond.notify_all()

    def send(self, engaged: bool, *, wait_for: frozenset[int] | None = None,
             period_s: float = PERIOD_S, timeout_s: float = TIMEOUT_S) -> EstopResult:
        """Publish Estop(engaged) until every bridge in wait_for (default: the fleet) acks."""
        want = self.ids if wait_for is None else frozenset(wait_for)
        t_id = time.time()
        data = wire.encode(wire.Estop(engaged, t_id))
        t0 = time.monotonic()
        acked: dict[int, float] = {}
        sends = 0
        next_send = t0
        while True:
            now = time.monotonic()
            if now >= next_send:
                self.pub.put(data)
                sends += 1
                next_send = now + period_s
            with self.acks.cond:
                for rid, ack in self.acks.latest.items():
                    if rid in want and rid not in acked and ack.estop_t_pub == t_id \
                            and ack.engaged == engaged:
                        acked[rid] = time.monotonic() - t0
                if want <= acked.keys():
                    break
                if now - t0 >= timeout_s:
                    break
                self.acks.cond.wait(max(0.0, min(next_send, t0 + timeout_s) - time.monotonic()))
        return EstopResult(engaged, acked, tuple(sorted(want - acked.keys())), sends)

    def close(self) -> None:
        for ent in (self.sub, self.pub):
            with contextlib.suppress(zenoh.ZError):  # the session may be closing already
                ent.undeclare()
