"""The wire's two composite messages: one agent Output per frame, one MocapFrame per frame.

Part of the wire schema (`agent/net/wire.py` re-exports every name here, so callers use
`wire.encode_output`, `wire.mocap_frame_pose`, ...): each carries complete records of
agent/net/wire.py, so validation stays in one place. Why one message and not several:
docs/decisions.md §23.
"""

from __future__ import annotations

import struct

import numpy as np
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
_POSE_ID = struct.Struct("<H")


def encode_mocap_frame(poses: list[bytes]) -> bytes:
    """One mocap frame for the whole fleet: encoded MocapPose records (one per robot), kept
    as their fixed-size bodies after one header and a count."""
    head = wire.HEADER.size
    return b"".join([wire._head(wire.MsgType.MOCAP_FRAME), _FRAME_COUNT.pack(len(poses)),
                     *(p[head:] for p in poses)])


def _frame_bodies(payload: bytes) -> tuple[list[int] | None, str | None]:
    """Offsets of a MocapFrame's pose bodies, or (None, reason): the framing only (size,
    header, count, no robot twice); each body is validated when it is decoded."""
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
    offsets = [at + k * wire._MOCAP.size for k in range(count)]
    if len({_POSE_ID.unpack_from(payload, o)[0] for o in offsets}) != count:
        return None, "repeat"
    return offsets, None


def mocap_frame_pose(payload: bytes, robot_id: int, known_ids: frozenset[int] | None = None
                     ) -> tuple[wire.MocapPose | None, str | None]:
    """Robot `robot_id`'s pose in a MocapFrame (only that entry is decoded), or (None, reason);
    "absent" when the frame has no entry for it."""
    offsets, reason = _frame_bodies(payload)
    if offsets is None:
        return None, reason
    for o in offsets:
        if _POSE_ID.unpack_from(payload, o)[0] == robot_id:
            rec, why = wire._decode_mocap(payload[o:o + wire._MOCAP.size],
                                          wire._Check(robot_id, known_ids, None))
            return rec, why  # type: ignore[return-value]
    return None, "absent"


def mocap_frame_poses(payload: bytes, known_ids: frozenset[int] | None = None,
                      rejects: wire.RejectCounter | None = None) -> list[wire.MocapPose]:
    """Every valid pose of a MocapFrame (rejects counted: ``mocap_frame.<reason>`` for the
    framing, ``mocap_pose.<reason>`` for an entry, which costs only that entry)."""
    offsets, reason = _frame_bodies(payload)
    if offsets is None:
        if rejects is not None:
            rejects.add("mocap_frame", reason or "unknown")
        return []
    out: list[wire.MocapPose] = []
    for o in offsets:
        rec, why = wire._decode_mocap(payload[o:o + wire._MOCAP.size],
                                      wire._Check(None, known_ids, None))
        if rec is None:
            if rejects is not None:
                rejects.add("mocap_pose", why or "unknown")
        else:
            out.append(rec)  # type: ignore[arg-type]
    return out


# A MocapFrame's pose bodies as numpy records (the layout of wire._MOCAP, "<HBQdd3d"), so an
# agent reads the whole fleet's positions in one call, not one struct.unpack per robot.
_POSE_DTYPE = np.dtype({"names": ["id", "flags", "x", "y"], "formats": ["<u2", "u1", "<f8", "<f8"],
                        "offsets": [0, 2, 27, 35], "itemsize": wire._MOCAP.size})


def mocap_frame_xy(payload: bytes, known_ids: frozenset[int]
                   ) -> tuple[dict[int, tuple[float, float]] | None, str | None]:
    """{robot id: (x, y)} of every entry of a MocapFrame that is a known robot, not occluded,
    finite and within MAX_POSITION_M, or (None, reason) for bad framing. Entries failing
    those checks are left out (they are no position at all), never fatal."""
    offsets, reason = _frame_bodies(payload)
    if offsets is None:
        return None, reason
    at = wire.HEADER.size + 2
    rec = np.frombuffer(payload, dtype=_POSE_DTYPE, count=len(offsets), offset=at)
    x, y = rec["x"], rec["y"]
    with np.errstate(invalid="ignore"):
        ok = (rec["flags"] == 0) & (np.abs(x) <= wire.MAX_POSITION_M) & (
            np.abs(y) <= wire.MAX_POSITION_M)
    out: dict[int, tuple[float, float]] = {}
    for rid, xi, yi in zip(rec["id"][ok].tolist(), x[ok].tolist(), y[ok].tolist(), strict=True):
        if rid in known_ids:
            out[rid] = (xi, yi)
    return out, None
