"""THE wire schema of fiedler: key space, versioned binary encoding, validation.

Every process meets the others only through the keys and records defined here. The
encoding is explicit `struct` packing (little-endian, float64 for every physical quantity
so a lockstep run reproduces the in-process simulator bit for bit); no pickle.

Key space (``<ns>`` = ``fiedler/<fleet>``; ``<id>`` = robot id as decimal, 1..999):

======================================  ==============  =================================
key                                     record          published by
======================================  ==============  =================================
``<ns>/mocap``                          MocapFrame      mocap adapter, every frame: one
                                                        MocapPose per robot
``<ns>/agent/<id>/out``                 Output          agent, after a tick on a frame that
                                                        sends states: Command, AgentState
                                                        and (at diag_hz) Diag
``<ns>/agent/<id>/cmd``                 Output          agent, after every other tick: Command
                                                        (and Diag), for its bridge only
``<ns>/sim/truth/<id>``                 TruePose        loopback bridge (simulation only)
``<ns>/status/<process>``               Status          every process, a few Hz
``<ns>/estop``                          Estop           the operator (fiedler estop, run)
``<ns>/estop_ack/<id>``                 EstopAck        bridge, for every Estop it latched
``<ns>/alive/<role>/<id>``              liveliness      agent | bridge | mocap | recorder
======================================  ==============  =================================

One MocapFrame per frame for the fleet and one Output per agent and frame, not a message per
record: every message a process receives
costs it 70–85 µs of CPU whatever its size (docs/runtime-facts.md §7), and the bridge, the peers
and the recorder each take the part they need (`split_output`).

Record layout: a 4-byte header ``b"FD"``, version (u8), type (u8), then the body of the type.
Decoding never raises: `decode` returns ``(record, None)`` or ``(None, reason)``, and the
caller counts the reason. A record is rejected when its size is wrong, the header is unknown,
the type does not belong on the key, the id in the body differs from the id in the key, the
id is not in the fleet, or a float that must be finite is not.
"""

from __future__ import annotations

import json
import math
import struct
from collections import Counter
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from fiedler.agent.core.record import record
from fiedler.agent.net.plain_json import json_bytes

MAGIC = b"FD"
VERSION = 1
HEADER = struct.Struct("<2sBB")
MAX_JSON_BYTES = 8192  # [B] bound on Status and Diag bodies
MAX_PAYLOAD_BYTES = HEADER.size + 64 + 26 * 999 + 256  # a full link-state view fits
MAX_OUTPUT_BYTES = HEADER.size + 1 + 3 * 2 + MAX_PAYLOAD_BYTES + 64 + HEADER.size + 10 \
    + MAX_JSON_BYTES
"""[B] an Output: a Command, the largest AgentState and the largest Diag."""
ROLES = ("agent", "bridge", "mocap", "recorder", "vcreate")


class MsgType(IntEnum):
    MOCAP_POSE = 1
    AGENT_STATE = 2
    COMMAND = 3
    TRUE_POSE = 4
    ESTOP = 5
    STATUS = 6
    DIAG = 7
    ESTOP_ACK = 8
    OUTPUT = 9
    MOCAP_FRAME = 10


# ----------------------------------------------------------------------------- records


_HEADS = {t: HEADER.pack(MAGIC, VERSION, int(t)) for t in MsgType}  # packed once


@record
class MocapPose:
    """One robot in one mocap frame. occluded: no pose (x, y, theta are NaN on the wire).

    t_capture [s]: capture time (lockstep: experiment time frame·dt; real time: Unix time,
    already corrected by the source's reported latency). t_pub [s]: Unix time of publication.
    """

    robot_id: int
    frame: int
    t_capture: float
    t_pub: float
    x: float
    y: float
    theta: float
    occluded: bool = False


@record
class AgentState:
    """What an agent tells its peers after its tick of mocap frame `frame`.

    est = (y, z1, z2, w1, w2): the Yang et al. estimator state. t_capture: the capture stamp
    of the mocap frame used; t_pub: Unix time of publication (the source time stamp).
    """

    robot_id: int
    seq: int
    frame: int
    t_capture: float
    t_pub: float
    x: float
    y: float
    theta: float
    est: tuple[float, float, float, float, float]
    lambda2_hat: float
    released: bool
    round: int = 0  # Yang rounds done, r (agent.core.rounds)
    round_xy: tuple[float, float] = (0.0, 0.0)  # x(r) [m]
    round_est: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # s(r)
    prev_xy: tuple[float, float] = (0.0, 0.0)  # x(r − 1)
    prev_est: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    view: tuple[tuple[int, int, float, float], ...] = ()  # link state: (id, stamp, x, y)


@record
class Command:
    """(v [m/s], ω [rad/s]) for one robot, computed from mocap frame `frame`."""

    robot_id: int
    seq: int
    frame: int
    t_capture: float
    t_pub: float
    v: float
    omega: float


@record
class TruePose:
    """Simulated ground truth of a loopback robot after `step` integration steps.

    Lockstep: step n is the pose at the start of mocap frame n, t_sim = n·dt.
    """

    robot_id: int
    step: int
    t_sim: float
    x: float
    y: float
    theta: float
    v: float
    omega: float


@dataclass(frozen=True, slots=True)
class Estop:
    """Emergency stop: engaged=True stops every bridge until a record with engaged=False."""

    engaged: bool
    t_pub: float


@dataclass(frozen=True, slots=True)
class EstopAck:
    """A bridge's answer to one Estop: it holds `engaged` since it got the Estop whose t_pub is
    `estop_t_pub` (the Estop's identity: its sender repeats it until every bridge acks)."""

    robot_id: int
    engaged: bool
    estop_t_pub: float
    t_pub: float


@dataclass(frozen=True, slots=True)
class Status:
    """A process's health and counters (a JSON object, at most MAX_JSON_BYTES)."""

    process: str
    body: dict[str, Any]


@record
class Diag:
    """An agent's per-tick diagnostics (fields of agent.tick.Diagnostics, JSON)."""

    robot_id: int
    frame: int
    body: dict[str, Any]


Record = MocapPose | AgentState | Command | TruePose | Estop | Status | Diag | EstopAck

# ----------------------------------------------------------------------------- structs

_MOCAP = struct.Struct("<HBQdd3d")
MAX_FRAME_POSES = 999
MAX_MOCAP_FRAME_BYTES = HEADER.size + 2 + MAX_FRAME_POSES * _MOCAP.size
MAX_SAMPLE_BYTES = max(MAX_PAYLOAD_BYTES, MAX_OUTPUT_BYTES, MAX_MOCAP_FRAME_BYTES)
"""[B] the largest payload any fiedler key carries (a MocapFrame of 999 robots: ≈ 51 kB)."""
_STATE = struct.Struct("<HBQQdd3d5dd")
_ROUND = struct.Struct("<Q2d5d2d5dH")  # round, x(r), s(r), x(r−1), s(r−1), view entries
_VIEW = struct.Struct("<Hqdd")  # robot id, stamp (mocap frame), x, y
# The same entry as a numpy record, to read a whole view in one call (no per-entry Python).
_VIEW_DTYPE = np.dtype({"names": ["id", "stamp", "x", "y"], "formats": ["<u2", "<i8", "<f8", "<f8"],
                        "offsets": [0, 2, 10, 18], "itemsize": _VIEW.size})
_VIEW_PACK: dict[int, struct.Struct] = {}  # entry count → a Struct packing that many at once
MAX_VIEW = 999
_CMD = struct.Struct("<HBQQdddd")
_TRUTH = struct.Struct("<HQd3ddd")
_ESTOP = struct.Struct("<Bd")
_ESTOP_ACK = struct.Struct("<HBdd")
_DIAG_HEAD = struct.Struct("<HQ")

_F_OCCLUDED = 1
_F_RELEASED = 1

# Bounds of a plausible record, checked on decode before any field reaches arithmetic, an
# array or struct.pack downstream: a 64-bit frame number from a mutated packet overflowed the
# estimator's int64 stamps and killed agents; a stamp before the recorder's frame 0 made a
# negative log time that struct.pack refused (issue 17).
MAX_FRAME = 2**40
"""Largest frame, step, sequence or round number: 348 years at 100 Hz, far inside int64."""
MAX_TIME_S = 1e10
"""[s] stamps are Unix time (≈1.8e9 today) or experiment time: 0 ≤ t ≤ MAX_TIME_S."""
MAX_POSITION_M = 1e4
"""[m] |x|, |y| of a pose in a lab (and |θ| in rad): larger is a corrupted record."""
MAX_VALUE = 1e9
"""|value| of estimator states, λ̂2, velocities: finite is not enough (1e300² is inf)."""


def _head(t: MsgType) -> bytes:
    return _HEADS[t]


# map / min / max run in C: a generator per check was a tenth of an agent's Python per frame.
def _finite(*xs: float) -> bool:
    return all(map(math.isfinite, xs))


def _counts_ok(*ns: int) -> bool:
    return min(ns) >= 0 and max(ns) <= MAX_FRAME


def _times_ok(*ts: float) -> bool:
    return _bounded(MAX_TIME_S, *ts) and min(ts) >= 0.0


def _bounded(limit: float, *xs: float) -> bool:
    """|x| ≤ limit for every x; False for a NaN, which min and max may pass over but a sum of
    bounded numbers carries (it cannot overflow)."""
    total = sum(xs)
    return min(xs) >= -limit and max(xs) <= limit and total == total


def encode(rec: Record) -> bytes:
    """Serialize one record (header + body). Raises ValueError on a record that would be
    rejected by `decode` (non-finite values, oversized JSON), so bad data never leaves."""
    encoder = _ENCODERS.get(type(rec))
    if encoder is None:
        raise TypeError(f"not a wire record: {type(rec).__name__}")
    return encoder(rec)  # type: ignore[operator]


def _encode_mocap_pose(rec: MocapPose) -> bytes:
    if rec.occluded:
        x = y = th = math.nan
    else:
        x, y, th = rec.x, rec.y, rec.theta
        if not _finite(x, y, th):
            raise ValueError(f"non-finite pose for robot {rec.robot_id}: {(x, y, th)}")
    body = _MOCAP.pack(
        rec.robot_id, _F_OCCLUDED if rec.occluded else 0, rec.frame, rec.t_capture,
        rec.t_pub, x, y, th,
    )
    return _head(MsgType.MOCAP_POSE) + body


def _encode_agent_state(rec: AgentState) -> bytes:
    vals = (rec.x, rec.y, rec.theta, *rec.est, rec.lambda2_hat)
    if not _finite(*vals):
        raise ValueError(f"non-finite agent state for robot {rec.robot_id}: {vals}")
    rnd = (*rec.round_xy, *rec.round_est, *rec.prev_xy, *rec.prev_est)
    count = len(rec.view)
    flat = [v for entry in rec.view for v in entry]
    if not _finite(*rnd) or (count and not (_finite(*flat[2::4]) and _finite(*flat[3::4]))):
        raise ValueError(f"non-finite round or view data for robot {rec.robot_id}")
    if count > MAX_VIEW:
        raise ValueError(f"view of robot {rec.robot_id} has {count} > {MAX_VIEW}")
    body = _STATE.pack(
        rec.robot_id, _F_RELEASED if rec.released else 0, rec.seq, rec.frame,
        rec.t_capture, rec.t_pub, *vals,
    ) + _ROUND.pack(rec.round, *rnd, len(rec.view))
    if count:
        packer = _VIEW_PACK.get(count)
        if packer is None:
            packer = _VIEW_PACK[count] = struct.Struct("<" + "Hqdd" * count)
        body += packer.pack(*flat)
    return _head(MsgType.AGENT_STATE) + body


def _encode_command(rec: Command) -> bytes:
    if not _finite(rec.v, rec.omega):
        raise ValueError(f"non-finite command for robot {rec.robot_id}")
    body = _CMD.pack(
        rec.robot_id, 0, rec.seq, rec.frame, rec.t_capture, rec.t_pub, rec.v, rec.omega
    )
    return _head(MsgType.COMMAND) + body


def _encode_true_pose(rec: TruePose) -> bytes:
    vals = (rec.x, rec.y, rec.theta, rec.v, rec.omega)
    if not _finite(*vals):
        raise ValueError(f"non-finite true pose for robot {rec.robot_id}")
    return _head(MsgType.TRUE_POSE) + _TRUTH.pack(rec.robot_id, rec.step, rec.t_sim, *vals)


def _encode_estop(rec: Estop) -> bytes:
    return _head(MsgType.ESTOP) + _ESTOP.pack(1 if rec.engaged else 0, rec.t_pub)


def _encode_estop_ack(rec: EstopAck) -> bytes:
    if not _finite(rec.estop_t_pub, rec.t_pub):
        raise ValueError(f"non-finite estop ack of robot {rec.robot_id}")
    return _head(MsgType.ESTOP_ACK) + _ESTOP_ACK.pack(
        rec.robot_id, 1 if rec.engaged else 0, rec.estop_t_pub, rec.t_pub)


def _encode_status(rec: Status) -> bytes:
    data = json_bytes({"process": rec.process, **rec.body})
    if len(data) > MAX_JSON_BYTES:
        raise ValueError(f"status of {rec.process} is {len(data)} B > {MAX_JSON_BYTES}")
    return _head(MsgType.STATUS) + data


def _encode_diag(rec: Diag) -> bytes:
    data = json_bytes(rec.body)
    if len(data) > MAX_JSON_BYTES:
        raise ValueError(f"diag of robot {rec.robot_id} is {len(data)} B")
    return _head(MsgType.DIAG) + _DIAG_HEAD.pack(rec.robot_id, rec.frame) + data


_ENCODERS = {
    MocapPose: _encode_mocap_pose,
    AgentState: _encode_agent_state,
    Command: _encode_command,
    TruePose: _encode_true_pose,
    Estop: _encode_estop,
    EstopAck: _encode_estop_ack,
    Status: _encode_status,
    Diag: _encode_diag,
}



# ----------------------------------------------------------------------------- keys


_CLASSIFIED: dict[tuple[str, str], tuple[MsgType | None, str | None]] = {}


@dataclass(frozen=True, slots=True)
class KeySpace:
    """The keys of one fleet. fleet: a single key chunk (no '/', '*', '$', '?', '#')."""

    fleet: str

    def __post_init__(self) -> None:
        if not self.fleet or any(c in self.fleet for c in "/*$?# "):
            raise ValueError(f"invalid fleet name {self.fleet!r}: one key chunk, no / * $ ? #")

    @property
    def ns(self) -> str:
        return f"fiedler/{self.fleet}"

    @property
    def all(self) -> str:
        return f"{self.ns}/**"

    @property
    def mocap(self) -> str:
        return f"{self.ns}/mocap"

    def out(self, rid: int | str) -> str:
        return f"{self.ns}/agent/{rid}/out"

    def cmd(self, rid: int | str) -> str:
        """An agent's Outputs without a state (state_every > 1): the peers never hear them."""
        return f"{self.ns}/agent/{rid}/cmd"

    def truth(self, rid: int | str) -> str:
        return f"{self.ns}/sim/truth/{rid}"

    def status(self, process: str) -> str:
        return f"{self.ns}/status/{process}"

    @property
    def estop(self) -> str:
        return f"{self.ns}/estop"

    def estop_ack(self, rid: int | str) -> str:
        return f"{self.ns}/estop_ack/{rid}"

    def alive(self, role: str, ident: int | str) -> str:
        if role not in ROLES:
            raise ValueError(f"unknown liveliness role {role!r}; roles are {ROLES}")
        return f"{self.ns}/alive/{role}/{ident}"

    def alive_all(self, role: str = "*") -> str:
        return f"{self.ns}/alive/{role}/*"

    def classify(self, key: str) -> tuple[MsgType | None, str | None]:
        """Key → (expected record type, id or process chunk). (None, None) if not ours;
        liveliness keys give (None, "<role>/<id>")."""
        # A fleet has a few dozen keys, each seen at 100 Hz by the recorder: parse each once.
        # Bounded, as any peer may publish under the namespace.
        hit = _CLASSIFIED.get((self.fleet, key))
        if hit is None:
            if len(_CLASSIFIED) > 4096:
                _CLASSIFIED.clear()
            hit = _CLASSIFIED[(self.fleet, key)] = self._classify(key)
        return hit

    def _classify(self, key: str) -> tuple[MsgType | None, str | None]:
        prefix = self.ns + "/"
        if not key.startswith(prefix):
            return None, None
        parts = key[len(prefix):].split("/")
        match parts:
            case ["mocap"]:
                return MsgType.MOCAP_FRAME, ""
            case ["agent", rid, "out" | "cmd"]:
                return MsgType.OUTPUT, rid
            case ["sim", "truth", rid]:
                return MsgType.TRUE_POSE, rid
            case ["status", proc]:
                return MsgType.STATUS, proc
            case ["estop"]:
                return MsgType.ESTOP, ""
            case ["estop_ack", rid]:
                return MsgType.ESTOP_ACK, rid
            case ["alive", role, ident]:
                return None, f"{role}/{ident}"
        return None, None


def parse_id(chunk: str | None, known_ids: frozenset[int] | None) -> int | None:
    """A key's id chunk → robot id, or None when it is not a known robot id."""
    if chunk is None or not chunk.isdigit() or len(chunk) > 3:
        return None
    rid = int(chunk)
    if known_ids is not None and rid not in known_ids:
        return None
    return rid


# ----------------------------------------------------------------------------- decode

_FIXED_SIZE = {
    MsgType.MOCAP_POSE: _MOCAP.size,
    MsgType.COMMAND: _CMD.size,
    MsgType.TRUE_POSE: _TRUTH.size,
    MsgType.ESTOP: _ESTOP.size,
    MsgType.ESTOP_ACK: _ESTOP_ACK.size,
}


def _json_object(data: bytes) -> dict[str, Any] | None:
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite JSON constant {name}")


def state_view_count(payload: bytes) -> int:
    """The number of view entries an AgentState payload says it carries (0 if it is none)."""
    at = HEADER.size + _STATE.size + _ROUND.size
    if len(payload) < at:
        return 0
    return int(_ROUND.unpack_from(payload, HEADER.size + _STATE.size)[-1])


def decode(
    payload: bytes,
    expected: MsgType,
    key_id: int | str | None = None,
    known_ids: frozenset[int] | None = None,
    view_within: tuple[float, float, float] | None = None,
) -> tuple[Record | None, str | None]:
    """Validate and decode one payload received on a key that carries `expected` records.

    key_id: the robot id (int) or process name (str) parsed from the key; the body must
    agree. known_ids: the fleet's robot ids. view_within = (x, y, d): an AgentState whose
    sender stands d [m] or farther from (x, y) comes with an empty view, neither parsed nor
    checked (its receiver ignores the view of a sender that far: decisions §21). Returns
    (record, None) or (None, reason) where reason is a short counter name: size, magic,
    version, type, json, id, unknown_id, nonfinite, range (a number outside the MAX_* bounds).
    """
    n = len(payload)
    if n < HEADER.size or n > MAX_PAYLOAD_BYTES:
        return None, "size"
    magic, version, mtype = HEADER.unpack_from(payload)
    if magic != MAGIC:
        return None, "magic"
    if version != VERSION:
        return None, "version"
    if mtype != int(expected) or expected not in _DECODERS:  # an Output is split, not decoded
        return None, "type"
    body = payload[HEADER.size:]
    fixed = _FIXED_SIZE.get(expected)
    if fixed is not None and len(body) != fixed:
        return None, "size"
    return _DECODERS[expected](body, _Check(key_id, known_ids, view_within))


Decoded = tuple["Record | None", "str | None"]


@record
class _Check:
    """What a record's body is checked against: the key's id, the fleet, the view's reach."""

    key_id: int | str | None
    known_ids: frozenset[int] | None
    view_within: tuple[float, float, float] | None

    def id_ok(self, rid: int) -> str | None:
        if self.known_ids is not None and rid not in self.known_ids:
            return "unknown_id"
        if self.key_id is not None and rid != self.key_id:
            return "id"
        return None


def _decode_mocap(body: bytes, c: _Check) -> Decoded:
    return _mocap_record(_MOCAP.unpack(body), c)


def _mocap_record(values: tuple, c: _Check) -> Decoded:
    """A MocapPose from its unpacked body (a MocapFrame unpacks all its entries at once)."""
    rid, flags, frame, t_cap, t_pub, x, y, th = values
    if (bad := c.id_ok(rid)) is not None:
        return None, bad
    occluded = bool(flags & _F_OCCLUDED)
    if flags & ~_F_OCCLUDED:
        return None, "flags"
    if not _finite(t_cap, t_pub):
        return None, "nonfinite"
    if not occluded and not _finite(x, y, th):
        return None, "nonfinite"
    if not (_counts_ok(frame) and _times_ok(t_cap, t_pub)) or (
            not occluded and not _bounded(MAX_POSITION_M, x, y, th)):
        return None, "range"
    if occluded:
        x = y = th = math.nan
    return MocapPose(rid, frame, t_cap, t_pub, x, y, th, occluded), None


def _decode_state(body: bytes, c: _Check) -> Decoded:
    head = _STATE.size + _ROUND.size
    if len(body) < head:
        return None, "size"
    rnd = _ROUND.unpack_from(body, _STATE.size)
    count = rnd[-1]
    if count > MAX_VIEW or len(body) != head + count * _VIEW.size:
        return None, "size"
    vals = _STATE.unpack_from(body)
    rid, flags, seq, frame, t_cap, t_pub = vals[:6]
    if (bad := c.id_ok(rid)) is not None:
        return None, bad
    if not _finite(*vals[4:], *rnd[1:-1]):
        return None, "nonfinite"
    x, y, th = vals[6:9]
    if not (_counts_ok(seq, frame, rnd[0]) and _times_ok(t_cap, t_pub)
            and _bounded(MAX_POSITION_M, x, y, th, *rnd[1:3], *rnd[8:10])
            and _bounded(MAX_VALUE, *vals[9:15], *rnd[3:8], *rnd[10:15])):
        return None, "range"
    if count and c.view_within is not None and \
            math.hypot(x - c.view_within[0], y - c.view_within[1]) >= c.view_within[2]:
        count = 0
    view: tuple[tuple[int, int, float, float], ...] = ()
    if count:
        # one numpy call to unpack, then the checks on Python floats: at a few entries, each
        # numpy reduction cost more than the whole check (issue 16)
        view = tuple(np.frombuffer(body, dtype=_VIEW_DTYPE, count=count, offset=head).tolist())
        ids, stamps, xs, ys = zip(*view, strict=True)
        if not (_finite(*xs) and _finite(*ys)):
            return None, "nonfinite"
        if not (_bounded(MAX_POSITION_M, *xs, *ys) and min(stamps) >= -1
                and max(stamps) <= MAX_FRAME):
            return None, "range"
        if c.known_ids is not None and not frozenset(c.known_ids).issuperset(ids):
            return None, "unknown_id"
    est = tuple(vals[9:14])
    return AgentState(
        rid, seq, frame, t_cap, t_pub, x, y, th, est, vals[14],  # type: ignore[arg-type]
        bool(flags & _F_RELEASED), rnd[0], rnd[1:3], rnd[3:8], rnd[8:10],  # type: ignore[arg-type]
        rnd[10:15], view,  # type: ignore[arg-type]
    ), None


def _decode_command(body: bytes, c: _Check) -> Decoded:
    rid, _flags, seq, frame, t_cap, t_pub, v, om = _CMD.unpack(body)
    if (bad := c.id_ok(rid)) is not None:
        return None, bad
    if not _finite(t_cap, t_pub, v, om):
        return None, "nonfinite"
    if not (_counts_ok(seq, frame) and _times_ok(t_cap, t_pub) and _bounded(MAX_VALUE, v, om)):
        return None, "range"
    return Command(rid, seq, frame, t_cap, t_pub, v, om), None


def _decode_truth(body: bytes, c: _Check) -> Decoded:
    rid, step, t_sim, x, y, th, v, om = _TRUTH.unpack(body)
    if (bad := c.id_ok(rid)) is not None:
        return None, bad
    if not _finite(t_sim, x, y, th, v, om):
        return None, "nonfinite"
    if not (_counts_ok(step) and _times_ok(t_sim) and _bounded(MAX_POSITION_M, x, y, th)
            and _bounded(MAX_VALUE, v, om)):
        return None, "range"
    return TruePose(rid, step, t_sim, x, y, th, v, om), None


_TRUTH_ROW = np.dtype({"names": ["rid", "step", "t", "x", "y", "th", "v", "om"],
                       "formats": ["<u2", "<u8"] + ["<f8"] * 6,
                       "offsets": [0, 2, 10, 18, 26, 34, 42, 50], "itemsize": _TRUTH.size})


def truth_rows(payloads: list[bytes], key_ids: list[int], known_ids: frozenset[int] | None
               ) -> list[tuple | None]:
    """The fields of `TruePose` (robot id, step, t_sim, x, y, θ, v, ω) of each payload that
    `decode` accepts as a TruePose on a key of id key_ids[i], None for any other (`decode`
    says why). `_decode_truth`'s checks on every row at once: the recorder's drain pass."""
    size, head = HEADER.size + _TRUTH.size, _head(MsgType.TRUE_POSE)
    take = [i for i, p in enumerate(payloads) if len(p) == size and p[:HEADER.size] == head]
    out: list[tuple | None] = [None] * len(payloads)
    if not take:
        return out
    a = np.frombuffer(b"".join([payloads[i][HEADER.size:] for i in take]), dtype=_TRUTH_ROW)
    ok = a["rid"] == np.array([key_ids[i] for i in take])
    if known_ids is not None:
        ok &= np.isin(a["rid"], np.fromiter(known_ids, dtype=np.int64))
    with np.errstate(invalid="ignore"):  # NaN compares False: rejected
        ok &= (a["step"] <= MAX_FRAME) & (a["t"] >= 0.0) & (a["t"] <= MAX_TIME_S)
        for f, limit in (("x", MAX_POSITION_M), ("y", MAX_POSITION_M), ("th", MAX_POSITION_M),
                         ("v", MAX_VALUE), ("om", MAX_VALUE)):
            ok &= np.abs(a[f]) <= limit
    for i, good, row in zip(take, ok.tolist(), a.tolist(), strict=True):
        if good:
            out[i] = row
    return out


def _decode_estop(body: bytes, c: _Check) -> Decoded:
    engaged, t_pub = _ESTOP.unpack(body)
    if engaged > 1:
        return None, "flags"
    if not _finite(t_pub):
        return None, "nonfinite"
    if not _times_ok(t_pub):
        return None, "range"
    return Estop(bool(engaged), t_pub), None


def _decode_estop_ack(body: bytes, c: _Check) -> Decoded:
    rid, engaged, t_id, t_pub = _ESTOP_ACK.unpack(body)
    if (bad := c.id_ok(rid)) is not None:
        return None, bad
    if engaged > 1:
        return None, "flags"
    if not _finite(t_id, t_pub):
        return None, "nonfinite"
    if not _times_ok(t_id, t_pub):
        return None, "range"
    return EstopAck(rid, bool(engaged), t_id, t_pub), None


def _decode_status(body: bytes, c: _Check) -> Decoded:
    obj = _json_object(body)
    if obj is None or not isinstance(obj.get("process"), str):
        return None, "json"
    proc = obj.pop("process")
    if c.key_id is not None and proc != c.key_id:
        return None, "id"
    return Status(proc, obj), None


def _decode_diag(body: bytes, c: _Check) -> Decoded:
    if len(body) < _DIAG_HEAD.size:
        return None, "size"
    rid, frame = _DIAG_HEAD.unpack_from(body)
    if (bad := c.id_ok(rid)) is not None:
        return None, bad
    if not _counts_ok(frame):
        return None, "range"
    obj = _json_object(body[_DIAG_HEAD.size:])
    if obj is None:
        return None, "json"
    return Diag(rid, frame, obj), None


_DECODERS = {
    MsgType.MOCAP_POSE: _decode_mocap,
    MsgType.AGENT_STATE: _decode_state,
    MsgType.COMMAND: _decode_command,
    MsgType.TRUE_POSE: _decode_truth,
    MsgType.ESTOP: _decode_estop,
    MsgType.ESTOP_ACK: _decode_estop_ack,
    MsgType.STATUS: _decode_status,
    MsgType.DIAG: _decode_diag,
}


class RejectCounter:
    """Counts rejected messages by key kind and reason (e.g. ``mocap.nonfinite``).

    Not thread-safe on its own: each process updates it from its single worker thread.
    """

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def add(self, kind: str, reason: str) -> None:
        self.counts[f"{kind}.{reason}"] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)


# The composite messages (Output, MocapFrame) and the decoding of any sample of the key
# space live in agent/net/frames.py, built from the records above; `wire.encode_output` etc.
# resolve there on first use (PEP 562), so either module may be imported first.
_FRAMES = frozenset({"OUTPUT_PARTS", "encode_output", "split_output", "output_part",
                     "encode_mocap_frame",
                     "mocap_frame_pose", "mocap_frame_poses", "mocap_frame_xy",
                     "mocap_frame_view", "decode_sample", "decode_samples", "NO_VIEW"})


def __getattr__(name: str) -> Any:
    if name in _FRAMES:
        from fiedler.agent.net import frames

        value = globals()[name] = getattr(frames, name)  # resolved once, not per call
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
