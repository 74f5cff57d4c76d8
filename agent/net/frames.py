"""The wire's two composite messages (one agent Output per frame, one MocapFrame per frame)
and the decoding of any sample of the key space into its records (`decode_samples`).

Part of the wire schema (`agent/net/wire.py` re-exports every name here, so callers use
`wire.encode_output`, `wire.mocap_frame_pose`, ...): each carries complete records of
agent/net/wire.py, so validation stays in one place. Why one message and not several:
docs/decisions.md §23.
"""

from __future__ import annotations

import struct

from fiedler.agent.net import wire

_OUTPUT_COUNT = struct.Struct("<B")
_OUTPUT_LEN = struct.Struct("<H")
OUTPUT_PARTS = (wire.MsgType.COMMAND, wire.MsgType.AGENT_STATE, wire.MsgType.DIAG)
"""What an Output may carry, at most one of each (a Command in all but a lockstep re-send)."""


def encode_output(*parts: bytes | None) -> bytes:
    """One agent frame as one payload: the encoded records given (None skipped), in order."""
    body = [p for p in parts if p is not None]
    out = [wire._head(wire.MsgType.OUTPUT), _OUTPUT_COUNT.pack(len(body))]
    for p in body:
        out += [_OUTPUT_LEN.pack(len(p)), p]
    return b"".join(out)


def split_output(payload: bytes) -> tuple[dict[wire.MsgType, bytes] | None, str | None]:
    """An Output's parts by record type, each still to be decoded, or (None, reason).

    Only the framing is checked here (size, header, part lengths, part types, no repeats,
    no trailing bytes); each part is then validated by `decode` as if it came alone.
    """
    n = len(payload)
    if n < wire.HEADER.size + 1 or n > wire.MAX_OUTPUT_BYTES:
        return None, "size"
    magic, version, mtype = wire.HEADER.unpack_from(payload)
    if magic != wire.MAGIC:
        return None, "magic"
    if version != wire.VERSION:
        return None, "version"
    if mtype != wire.MsgType.OUTPUT:
        return None, "type"
    count = payload[wire.HEADER.size]
    if not 1 <= count <= len(OUTPUT_PARTS):
        return None, "size"
    at = wire.HEADER.size + 1
    parts: dict[wire.MsgType, bytes] = {}
    for _ in range(count):
        if at + 2 > n:
            return None, "size"
        (size,) = _OUTPUT_LEN.unpack_from(payload, at)
        at += 2
        if size < wire.HEADER.size or at + size > n:
            return None, "size"
        part = payload[at:at + size]
        at += size
        ptype = part[3]
        if ptype not in _OUTPUT_TYPES:
            return None, "type"
        if _OUTPUT_TYPES[ptype] in parts:
            return None, "repeat"
        parts[_OUTPUT_TYPES[ptype]] = part
    if at != n:
        return None, "size"
    return parts, None


_OUTPUT_TYPES = {int(t): t for t in OUTPUT_PARTS}


def output_part(payload: bytes, want: wire.MsgType,
                rejects: wire.RejectCounter | None = None) -> bytes | None:
    """The `want` part of an Output, still encoded; None when the Output carries none or its
    framing is rejected (counted as ``output.<reason>``)."""
    parts, reason = split_output(payload)
    if parts is None:
        if rejects is not None:
            rejects.add("output", reason or "unknown")
        return None
    return parts.get(want)

_FRAME_COUNT = struct.Struct("<H")


def encode_mocap_frame(poses: list[bytes]) -> bytes:
    """One mocap frame for the whole fleet: encoded MocapPose records (one per robot), kept
    as their fixed-size bodies after one header and a count."""
    head = wire.HEADER.size
    return b"".join([wire._head(wire.MsgType.MOCAP_FRAME), _FRAME_COUNT.pack(len(poses)),
                     *(p[head:] for p in poses)])


def _frame_entries(payload: bytes) -> tuple[list[tuple] | None, str | None]:
    """A MocapFrame's pose bodies, unpacked (wire._MOCAP's fields), or (None, reason): the
    framing only (size, header, count, no robot twice); each entry is validated when it is
    read. One struct call for the whole frame, not one per robot."""
    n = len(payload)
    if n < wire.HEADER.size + 2 or n > wire.MAX_MOCAP_FRAME_BYTES:
        return None, "size"
    magic, version, mtype = wire.HEADER.unpack_from(payload)
    if magic != wire.MAGIC:
        return None, "magic"
    if version != wire.VERSION:
        return None, "version"
    if mtype != wire.MsgType.MOCAP_FRAME:
        return None, "type"
    (count,) = _FRAME_COUNT.unpack_from(payload, wire.HEADER.size)
    at = wire.HEADER.size + 2
    if count > wire.MAX_FRAME_POSES or n != at + count * wire._MOCAP.size:
        return None, "size"
    entries = list(wire._MOCAP.iter_unpack(memoryview(payload)[at:]))
    if len({e[0] for e in entries}) != count:
        return None, "repeat"
    return entries, None


def mocap_frame_pose(payload: bytes, robot_id: int, known_ids: frozenset[int] | None = None
                     ) -> tuple[wire.MocapPose | None, str | None]:
    """Robot `robot_id`'s pose in a MocapFrame (only that entry is validated), or
    (None, reason); "absent" when the frame has no entry for it."""
    entries, reason = _frame_entries(payload)
    if entries is None:
        return None, reason
    return _own_pose(entries, robot_id, known_ids)


def _own_pose(entries: list[tuple], robot_id: int, known_ids: frozenset[int] | None
              ) -> tuple[wire.MocapPose | None, str | None]:
    for e in entries:
        if e[0] == robot_id:
            return wire._mocap_record(e, wire._Check(robot_id, known_ids, None))  # type: ignore
    return None, "absent"


def mocap_frame_poses(payload: bytes, known_ids: frozenset[int] | None = None,
                      rejects: wire.RejectCounter | None = None) -> list[wire.MocapPose]:
    """Every valid pose of a MocapFrame (rejects counted: ``mocap_frame.<reason>`` for the
    framing, ``mocap_pose.<reason>`` for an entry, which costs only that entry)."""
    entries, reason = _frame_entries(payload)
    if entries is None:
        if rejects is not None:
            rejects.add("mocap_frame", reason or "unknown")
        return []
    out: list[wire.MocapPose] = []
    check = wire._Check(None, known_ids, None)
    for e in entries:
        rec, why = wire._mocap_record(e, check)
        if rec is None:
            if rejects is not None:
                rejects.add("mocap_pose", why or "unknown")
        else:
            out.append(rec)  # type: ignore[arg-type]
    return out


def _positions(entries: list[tuple], known_ids: frozenset[int]) -> dict[int, tuple[float, float]]:
    """{id: (x, y)} of the entries that are a known robot, not occluded (no flag at all),
    and finite within MAX_POSITION_M (a NaN fails both comparisons)."""
    lim = wire.MAX_POSITION_M
    return {e[0]: (e[5], e[6]) for e in entries
            if e[1] == 0 and e[0] in known_ids and -lim <= e[5] <= lim and -lim <= e[6] <= lim}


def mocap_frame_xy(payload: bytes, known_ids: frozenset[int]
                   ) -> tuple[dict[int, tuple[float, float]] | None, str | None]:
    """{robot id: (x, y)} of every entry of a MocapFrame that is a known robot, not occluded,
    finite and within MAX_POSITION_M, or (None, reason) for bad framing. Entries failing
    those checks are left out (they are no position at all), never fatal."""
    entries, reason = _frame_entries(payload)
    if entries is None:
        return None, reason
    return _positions(entries, known_ids), None


def mocap_frame_view(payload: bytes, robot_id: int, known_ids: frozenset[int] | None = None
                     ) -> tuple[wire.MocapPose | None, str | None, dict[int, tuple[float, float]]]:
    """What an agent reads in a MocapFrame, in one pass: its own pose or (None, reason) as
    `mocap_frame_pose` gives them, and the positions `mocap_frame_xy` gives ({} for bad
    framing)."""
    entries, reason = _frame_entries(payload)
    if entries is None:
        return None, reason, {}
    seen = {} if known_ids is None else _positions(entries, known_ids)
    return (*_own_pose(entries, robot_id, known_ids), seen)


def decode_sample(
    keys: wire.KeySpace,
    key: str,
    payload: bytes,
    known_ids: frozenset[int] | None,
    rejects: wire.RejectCounter | None = None,
) -> wire.Record | None:
    """Classify a key of the fleet, validate its payload, count the reject if any. An Output
    gives its Command (or, without one, its first part); `decode_samples` gives every part."""
    recs = decode_samples(keys, key, payload, known_ids, rejects)
    return recs[0] if recs else None


NO_VIEW = (0.0, 0.0, 0.0)
"""`view_within` of a reader that never uses a state's view (the recorder, which logs no
views): every view is left unparsed, as a sender out of reach has its view left."""


def decode_samples(
    keys: wire.KeySpace,
    key: str,
    payload: bytes,
    known_ids: frozenset[int] | None,
    rejects: wire.RejectCounter | None = None,
    *,
    views: bool = True,
) -> list[wire.Record]:
    """Every valid record of one sample: one, the parts of an Output, or none (rejects
    counted by kind and reason: an Output's framing as ``output.<reason>``, its parts as the
    records they are, e.g. ``agent_state.nonfinite``). views=False: AgentStates come with an
    empty view, neither parsed nor checked."""
    mtype, chunk = keys.classify(key)
    if mtype is None:
        if rejects is not None and chunk is None:
            rejects.add("key", "unknown")
        return []
    kind = mtype.name.lower()
    key_id: int | str | None
    if mtype is wire.MsgType.STATUS:
        key_id = chunk
    elif mtype is wire.MsgType.ESTOP:
        key_id = None
    elif mtype is wire.MsgType.MOCAP_FRAME:
        return mocap_frame_poses(payload, known_ids, rejects)  # type: ignore[return-value]
    else:
        key_id = wire.parse_id(chunk, known_ids)
        if key_id is None:
            if rejects is not None:
                rejects.add(kind, "unknown_id")
            return []
    if mtype is wire.MsgType.OUTPUT:
        parts, reason = split_output(payload)
        if parts is None:
            if rejects is not None:
                rejects.add(kind, reason or "unknown")
            return []
        items = list(parts.items())
    else:
        items = [(mtype, payload)]
    out: list[wire.Record] = []
    within = None if views else NO_VIEW
    for ptype, part in items:
        rec, reason = wire.decode(part, ptype, key_id, known_ids, within)
        if rec is None:
            if rejects is not None:
                rejects.add(ptype.name.lower(), reason or "unknown")
        else:
            out.append(rec)
    return out
