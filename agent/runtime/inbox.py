"""What an agent has heard: the hand-over from Zenoh's threads (`Inbox`) and the agent
thread's book of its peers (`PeerBook`). Used by agent/runtime/agent_loop.py only."""

from __future__ import annotations

import heapq
import math
import operator
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
from fiedler.agent.net import wire

PEER_HISTORY = 8  # states kept per peer (lockstep needs n−1 while n may already be in)
MOCAP_QUEUE = 16  # own mocap frames kept when the tick falls behind (oldest dropped)

Liveness = tuple[int, bool]  # (robot id, alive)
_FRAME = operator.attrgetter("frame")  # in C: a lambda per state was a call per comparison


class Inbox:
    """Thread-safe handover from Zenoh callback threads to the agent thread."""

    def __init__(self, own_id: int, known_ids: frozenset[int], *,
                 faults: Any = None) -> None:
        self.own_id = own_id
        # Injected network faults (runtime.faults): each peer message is dropped, or held
        # until its delivery time, on receipt; seeded per robot so a run can be repeated.
        self.faults = faults if faults is not None and faults.active else None
        self.fault_rng = random.Random((faults.seed if faults else 0) * 1000 + own_id)
        self.delayed: list[tuple[float, int, int, bytes]] = []  # (due, order, rid, payload)
        self.fault_drops = 0
        self.fault_delayed = 0
        self.known_ids = known_ids
        # Peer states are read with the next own mocap frame, so they wake nobody (5 peers ×
        # 100 Hz of wake-ups, each a GIL hand-over, were the largest cost between frame
        # arrival and command; docs/runtime.md "Benchmarks"), except a lockstep wait for k
        # missing peers (wait_for_peers): it wakes at the k-th peer message since the last
        # take, as fewer cannot settle them all (docs/decisions.md §52).
        self.peers_heard = 0  # peer messages delivered since the last take()
        self.peer_need = math.inf  # ... at which a waiter wakes (inf: nobody waits for peers)
        self.cond = threading.Condition()
        self.mocap: deque[tuple[bytes, float]] = deque(maxlen=MOCAP_QUEUE)
        self.peers: dict[int, deque[bytes]] = {}
        self.liveliness: deque[tuple[int, bool]] = deque(maxlen=4096)
        self.mocap_overflow = 0
        self.key_rejects = 0
        self.generation = 0
        self.on_frame: Callable[[], None] | None = None  # told of every own frame, at once

    # -- called on Zenoh threads: no decoding, no Zenoh calls ----------------------------
    def on_mocap(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self.cond:
            if len(self.mocap) == self.mocap.maxlen:
                self.mocap_overflow += 1
            self.mocap.append((data, time.monotonic()))
            self.generation += 1
            self.cond.notify_all()
        if self.on_frame is not None:
            self.on_frame()

    def on_peer_state(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        parts = key.rsplit("/", 2)  # .../agent/<id>/out
        rid = wire.parse_id(parts[-2] if len(parts) == 3 else None, self.known_ids)
        data = sample.payload.to_bytes()
        with self.cond:
            if rid is None or rid == self.own_id:
                self.key_rejects += 1
                return
            if self.faults is not None:
                f = self.faults
                if self.fault_rng.random() < f.loss:
                    self.fault_drops += 1
                    return
                delay = max(0.0, f.delay_s + self.fault_rng.uniform(-f.jitter_s, f.jitter_s))
                if delay > 0.0:
                    self.fault_delayed += 1
                    heapq.heappush(self.delayed, (time.monotonic() + delay, self.fault_delayed,
                                                  rid, data))
                    return
            self._deliver(rid, data)
            self.peers_heard += 1
            if self.peers_heard >= self.peer_need:
                self.generation += 1
                self.cond.notify_all()

    def _deliver(self, rid: int, data: bytes) -> None:
        slot = self.peers.get(rid)
        if slot is None:
            slot = self.peers[rid] = deque(maxlen=PEER_HISTORY)
        slot.append(data)

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        rid = wire.parse_id(str(sample.key_expr).rsplit("/", 1)[-1], self.known_ids)
        if rid is None:
            return
        with self.cond:
            self.liveliness.append((rid, sample.kind == zenoh.SampleKind.PUT))
            self.generation += 1
            self.cond.notify_all()

    # -- called on the agent thread -------------------------------------------------------
    def take(self) -> tuple[list[tuple[bytes, float]], dict[int, list[bytes]], list[Liveness]]:
        with self.cond:
            now = time.monotonic()
            while self.delayed and self.delayed[0][0] <= now:
                _, _, rid, data = heapq.heappop(self.delayed)
                self._deliver(rid, data)
            mocap = list(self.mocap)
            self.mocap.clear()
            peers = {k: list(v) for k, v in self.peers.items() if v}
            for v in self.peers.values():
                v.clear()
            live = list(self.liveliness)
            self.liveliness.clear()
            self.peers_heard = 0
        return mocap, peers, live

    def wait(self, generation: int, timeout: float) -> int:
        """Block until something new arrived after `generation` or timeout [s]."""
        with self.cond:
            if self.generation == generation:
                self.cond.wait(timeout)
            return self.generation

    def wait_for_peers(self, generation: int, need: int, timeout: float) -> int:
        """`wait`, woken also once `need` peer messages came in since the last take()."""
        with self.cond:
            if self.generation == generation and self.peers_heard < need:
                self.peer_need = need
                try:
                    self.cond.wait(timeout)
                finally:
                    self.peer_need = math.inf
            return self.generation


@dataclass
class PeerBook:
    """The agent thread's view of its peers: liveliness and the last few decoded states."""

    alive: set[int] = field(default_factory=set)
    states: dict[int, deque[wire.AgentState]] = field(default_factory=dict)
    # Last known position of every peer ever heard from. A robot whose agent died is stopped
    # by its bridge's deadman and stays where it was: its neighbours keep avoiding it there.
    last_xy: dict[int, tuple[float, float]] = field(default_factory=dict)
    # Lockstep: the last few state frames for which each peer said it has no state (no pose of
    # its own that frame: occluded or rejected by the mocap's gate), so nobody waits for one.
    no_state: dict[int, deque[int]] = field(default_factory=dict)
    # The state of the highest frame in each peer's slot: `latest`, kept as states come in
    # (about one a frame) instead of searched for on every frame for every peer.
    newest: dict[int, wire.AgentState] = field(default_factory=dict)

    def add(self, st: wire.AgentState) -> None:
        slot = self.states.setdefault(st.robot_id, deque(maxlen=PEER_HISTORY))
        if slot and st.frame < slot[-1].frame and slot[-1].frame - st.frame > 10 * PEER_HISTORY:
            slot.clear()  # the peer restarted with a new frame count
        if slot and any(s.frame == st.frame for s in slot):
            return  # a re-publication (lockstep stall recovery)
        slot.append(st)
        self.newest[st.robot_id] = max(slot, key=_FRAME)
        self.last_xy[st.robot_id] = (st.x, st.y)

    def forget(self, rid: int) -> None:
        self.states.pop(rid, None)
        self.newest.pop(rid, None)
        self.no_state.pop(rid, None)

    def settled(self, rid: int, frame: int) -> bool:
        """Lockstep: is everything `rid` will send for `frame` in (its state, or its word that
        it has none)?"""
        return frame in self.no_state.get(rid, ()) or self.at_frame(rid, frame) is not None

    def has_none(self, rid: int, frame: int) -> None:
        self.no_state.setdefault(rid, deque(maxlen=PEER_HISTORY)).append(frame)

    def at_frame(self, rid: int, frame: int) -> wire.AgentState | None:
        for s in reversed(self.states.get(rid, ())):
            if s.frame == frame:
                return s
        return None

    def latest(self, rid: int) -> wire.AgentState | None:
        return self.newest.get(rid)
