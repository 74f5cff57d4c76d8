"""Recorded streams: publishers whose every record the recorder can count and recover.

Every record the log must hold (mocap poses, agent states, commands, diagnostics, true poses,
status) is published through `declare_logged_publisher`: a zenoh-ext advanced publisher that
numbers its samples (`sample.source_info.source_sn`, one counter per publisher and key), keeps
the last `CACHE_S` seconds of them in a cache and announces its latest number by a heartbeat
every `HEARTBEAT_S`. Ordinary subscribers (the agents, the bridges) receive exactly what they
received from a plain publisher and never wait for a retransmission: the control path keeps its
latency. The recorder subscribes with `declare_recovering_subscriber`: it sees gaps in the
numbers, asks the publisher's cache for what it missed (docs/runtime-facts.md §4) and hears of what
could not be recovered (a sample-miss listener).

Why: Zenoh's default congestion control drops a sample when a link's transmit queue is full for
1 ms, and a burst of six express mocap poses into one recorder link on a loaded 2-core machine
overflows the default two-batch queue; 17 % of `/tf` was lost that way in a 10 s
`fiedler run configs/formation.yaml` (docs/log_format.md, "Completeness").
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh
import zenoh.ext as zext

CACHE_S = 10.0
"""[s] of samples each logged publisher keeps for recovery (at its nominal rate)."""
HEARTBEAT_S = 0.2
"""[s] period of the heartbeat that tells a recorder the publisher's latest sequence number."""
MAX_CACHE_SAMPLES = 2000
MIN_CACHE_SAMPLES = 16


def cache_samples(rate_hz: float) -> int:
    """Cache depth [samples] for a stream published at `rate_hz`: CACHE_S worth, bounded."""
    n = int(CACHE_S * max(rate_hz, 0.0)) + 1
    return max(MIN_CACHE_SAMPLES, min(MAX_CACHE_SAMPLES, n))


class LoggedPublisher:
    """A zenoh-ext advanced publisher whose `undeclare` drops it instead of calling its own.

    zenoh-python's `AdvancedPublisher.undeclare()` ends the publisher's heartbeat task while it
    still holds the GIL; that task needs a runtime worker, and a worker may be waiting for the
    GIL to run a subscriber callback. With one worker (the capped runtime, the default) that hung
    stops (docs/decisions.md §46). Dropping the last reference undeclares the same way, with
    the GIL released first.
    """

    __slots__ = ("_pub",)

    def __init__(self, pub: Any) -> None:
        self._pub = pub

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def undeclare(self) -> None:
        if self._pub is None:
            raise zenoh.ZError("Undeclared publisher")
        self._pub = None  # the drop undeclares it, with the GIL released


def declare_logged_publisher(
    session: zenoh.Session, key: str, *, rate_hz: float = 100.0, **kwargs: Any
) -> LoggedPublisher:
    """A publisher of records the log must hold: numbered, cached for `CACHE_S`, heartbeat.

    kwargs (priority, express, congestion_control) go to the publisher as they would to
    `session.declare_publisher`; `put(payload)` works the same way.
    """
    return LoggedPublisher(zext.declare_advanced_publisher(
        session,
        key,
        # Replies BLOCK: a retransmission is what the recorder asked for because the first copy
        # was dropped on a full link; dropping the copy too would make recovery a lottery.
        cache=zext.CacheConfig(
            max_samples=cache_samples(rate_hz),
            replies_config=zext.RepliesConfig(congestion_control=zenoh.CongestionControl.BLOCK),
        ),
        sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True,
        **kwargs,
    ))


def declare_recovering_subscriber(session: zenoh.Session, key: str, handler: Any) -> Any:
    """The recorder's subscriber: fetches the cache of publishers it meets late, recovers the
    samples it missed (gaps seen in the numbers or by the heartbeat)."""
    return zext.declare_advanced_subscriber(
        session,
        key,
        handler,
        history=zext.HistoryConfig(detect_late_publishers=True),
        recovery=zext.RecoveryConfig(heartbeat=True),
        subscriber_detection=True,
    )


# ---------------------------------------------------------------------------------------------
# Counting what arrived


MAX_MISSING_TRACKED = 100_000
"""Sequence numbers remembered as missing over all streams (beyond: counted, not listed)."""

_TOPIC_OF_KIND = {
    "mocap": "/robots/all/pose",  # one MocapFrame: every robot's pose
    # an agent's Outputs: with a state (and its command, diagnostics) on `out`; the frames
    # between two states (state_every > 1) and zero commands on `cmd`
    "out": "/robots/{id}/estimator",
    "cmd": "/robots/{id}/command",
    "truth": "/robots/{id}/true_pose",
    "status": "/processes/{id}/status",
}


@dataclass
class StreamCount:
    """One publisher's stream as the recorder saw it, by its sequence numbers.

    first/last: lowest and highest number received; expected = last − first + 1; missing: numbers
    in [first, last] never received; recovered: received only because zenoh-ext fetched them
    from the publisher's cache. zenoh-ext hands recovered samples over in order, so recovered =
    received − direct, `direct` counted by a plain subscription on the same link.
    """

    first: int | None = None
    direct: int = 0
    """samples a plain (non-recovering) subscription received: the link's own delivery"""
    last: int | None = None
    received: int = 0
    duplicates: int = 0
    unsequenced: int = 0
    missing: set[int] = field(default_factory=set)
    missing_untracked: int = 0

    @property
    def expected(self) -> int:
        return 0 if self.first is None or self.last is None else self.last - self.first + 1

    @property
    def n_recovered(self) -> int:
        return max(0, self.received - self.direct)

    @property
    def n_missing(self) -> int:
        return len(self.missing) + self.missing_untracked


class StreamBook:
    """Per-key sequence accounting of everything the recorder receives (one writer thread;
    `on_miss` may come from a Zenoh thread and only takes a lock)."""

    def __init__(self) -> None:
        self.streams: dict[str, StreamCount] = {}
        self._tracked = 0
        self._lock = threading.Lock()
        self._zenoh_misses: dict[str, int] = {}

    def seen(self, key: str, sn: int | None) -> None:
        c = self.streams.get(key)
        if c is None:
            c = self.streams[key] = StreamCount()
        if sn is None:
            c.unsequenced += 1
            c.received += 1
            return
        if c.first is None or c.last is None:
            c.first = c.last = sn
        elif sn == c.last + 1:
            c.last = sn
        elif sn > c.last:
            self._gap(c, c.last + 1, sn)
            c.last = sn
        elif sn in c.missing:
            c.missing.discard(sn)
            self._tracked -= 1
        elif sn < c.first:  # history of a publisher met late: older than anything seen
            self._gap(c, sn + 1, c.first)
            c.first = sn
        else:
            c.duplicates += 1
            return
        c.received += 1

    def direct(self, key: str) -> None:
        """One sample of `key` on the plain subscription."""
        c = self.streams.get(key)
        if c is None:
            c = self.streams[key] = StreamCount()
        c.direct += 1

    def _gap(self, c: StreamCount, lo: int, hi: int) -> None:
        """Numbers lo..hi-1 have not arrived (yet)."""
        n = hi - lo
        if self._tracked + n > MAX_MISSING_TRACKED:
            c.missing_untracked += n
            return
        c.missing.update(range(lo, hi))
        self._tracked += n

    def on_miss(self, miss: Any) -> None:
        """zenoh-ext's sample-miss listener: `nb` samples of `source` could not be recovered."""
        with self._lock:
            src = str(miss.source)
            self._zenoh_misses[src] = self._zenoh_misses.get(src, 0) + int(miss.nb)

    def totals(self) -> dict[str, int]:
        cs = self.streams.values()
        with self._lock:
            zm = sum(self._zenoh_misses.values())
        return {"streams": len(self.streams), "expected": sum(c.expected for c in cs),
                "received": sum(c.received for c in cs),
                "recovered": sum(c.n_recovered for c in cs),
                "missing": sum(c.n_missing for c in cs), "zenoh_misses": zm}

    def heard(self) -> set[str]:
        """Keys of which at least one record arrived."""
        return {k for k, c in self.streams.items() if c.received}

    def summary(self, keys: Any, known: frozenset[int] | None = None,
                expect: Iterable[str] = ()) -> dict[str, Any]:
        """What the log's `completeness` metadata holds (docs/log_format.md): per stream the
        MCAP topic, robot id, expected, recorded, recovered, missing and the first missing
        numbers; totals. Every key of `expect` (expected_keys) of which no record arrived gets
        a row too, `heard` false: its publisher's count is unknown, so it cannot be a share."""
        out: dict[str, Any] = {}
        heard = self.heard()
        for key in sorted(self.streams):
            c = self.streams[key]
            topic, rid = stream_topic(keys, key)
            lost = _ranges(sorted(c.missing))
            out[key] = {
                "topic": topic, "robot_id": rid, "expected": c.expected,
                "recorded": c.received - c.unsequenced, "recovered": c.n_recovered,
                "missing": c.n_missing, "duplicates": c.duplicates,
                "unsequenced": c.unsequenced, "first_sn": c.first, "last_sn": c.last,
                "missing_sn": lost, "heard": key in heard,
            }
        never = sorted(set(expect) - heard)
        for key in never:
            out[key] = never_heard_row(keys, key)
        totals = {**self.totals(), "never_heard": len(never)}
        return {"method": "zenoh-ext source sequence numbers", "streams": dict(sorted(out.items())),
                "never_heard": never, "totals": totals}


NEVER_HEARD = "never heard"


def never_heard_row(keys: Any, key: str) -> dict[str, Any]:
    """The accounting of an expected stream no record of which arrived."""
    topic, rid = stream_topic(keys, key)
    return {"topic": topic, "robot_id": rid, "expected": 0, "recorded": 0, "recovered": 0,
            "missing": 0, "duplicates": 0, "unsequenced": 0, "first_sn": None, "last_sn": None,
            "missing_sn": [], "heard": False, "note": NEVER_HEARD}


def expected_keys(keys: Any, robot_ids: Iterable[int], heard: Iterable[str] = (),
                  joined: Iterable[str] = ()) -> list[str]:
    """The streams a run of the config's robots must hold, whoever was heard: the mocap's
    frames and status, and per robot its agent's outputs and status and its bridge's status;
    true poses and virtual-Create statuses of every robot once one robot's was heard (a
    simulating backend publishes them all; hardware none); the status of every process that
    joined (liveliness `<role>/<id>`). `cmd` is left out: an agent publishes on it only
    between states (state_every > 1) and for zero commands.

    The config's robots, not only the processes that joined: an agent that died before its
    liveliness token is the case this is for (docs/decisions.md §33).
    """
    ids = sorted(set(robot_ids))
    heard = set(heard)
    want = {keys.mocap, keys.status("mocap")}
    for rid in ids:
        want |= {keys.out(rid), keys.status(f"agent-{rid}"), keys.status(f"bridge-{rid}")}
    for who in joined:
        role, _, ident = who.partition("/")
        if role in ("agent", "bridge", "vcreate") and ident.isdigit() and int(ident) in ids:
            want.add(keys.status(f"{role}-{ident}"))
            if role == "vcreate":  # a virtual Create publishes its robot's true pose
                want.add(keys.truth(ident))
    for of in (keys.truth, lambda rid: keys.status(f"vcreate-{rid}")):
        family = {of(rid) for rid in ids}
        if family & (heard | want):
            want |= family
    return sorted(want)


def _ranges(sns: list[int]) -> list[list[int]]:
    """[1, 2, 3, 7] → [[1, 3], [7, 7]]: every missing sequence number, named compactly."""
    out: list[list[int]] = []
    for sn in sns:
        if out and sn == out[-1][1] + 1:
            out[-1][1] = sn
        else:
            out.append([sn, sn])
    return out


def stream_topic(keys: Any, key: str) -> tuple[str | None, int | None]:
    """The MCAP topic a wire key is logged on and its robot id (None, None if not logged)."""
    mtype, chunk = keys.classify(key)
    if mtype is None or chunk is None:
        return None, None
    kind = {"MOCAP_FRAME": "mocap", "OUTPUT": key.rsplit("/", 1)[-1], "TRUE_POSE": "truth",
            "STATUS": "status"}.get(mtype.name)
    if kind is None:
        return None, None
    rid = int(chunk) if chunk.isdigit() else None
    return _TOPIC_OF_KIND[kind].format(id=chunk), rid
