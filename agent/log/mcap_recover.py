"""Read what a damaged MCAP file still holds, chunk by chunk, and say what was lost.

`scan(data)` walks the file's top-level records itself (MCAP spec: opcode u8, length u64 LE,
content). Every chunk is decompressed and its CRC checked on its own, so one flipped byte
costs the one chunk it sits in, not the rest of the file. Where a record's length itself is
damaged, the walk resynchronises at the next chunk the file's chunk index names (when the
summary at the end is intact) or, without an index, at the next offset that parses as a chunk
with a valid CRC (a forward scan). A file cut short (a killed writer) yields every complete
chunk before the cut.

`repair(src, dst)` writes what `scan` recovered as a new, complete MCAP file (summary,
index, footer) that any stock reader opens: `fiedler log repair IN OUT`.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, Message, Metadata, Schema

MAGIC = b"\x89MCAP0\r\n"
_U64 = struct.Struct("<Q")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_CHUNK_INDEX, _OP_METADATA, _OP_DATA_END = 8, 12, 15
_MAX_OPCODE = 15
_READ_OPS = frozenset((_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA))
_SPAN = struct.Struct("<QQQ")  # a Chunk Index record's message start, end time, chunk offset


class ChunkSpan(NamedTuple):
    """What scan uses of a Chunk Index record (MCAP spec: its first three fields)."""

    message_start_time: int
    message_end_time: int
    chunk_start_offset: int

_COMPRESSIONS = ("", "zstd", "lz4")

# Anything damaged bytes can make the decoders raise: struct, zstandard, lz4, UTF-8 and the
# mcap record classes each have their own exceptions; a damaged record is skipped, whatever
# it raised.
_BAD: tuple[type[Exception], ...] = (Exception,)


@dataclass
class LostRegion:
    """Bytes of the file whose messages could not be read."""

    offset: int
    length: int
    reason: str
    t_start_ns: int | None = None
    t_end_ns: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"offset": self.offset, "length": self.length, "reason": self.reason,
                "t_start_s": None if self.t_start_ns is None else self.t_start_ns / 1e9,
                "t_end_s": None if self.t_end_ns is None else self.t_end_ns / 1e9}


@dataclass
class Scan:
    """What `scan` found. messages: (channel id, Message) in file order."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    chunks_read: int = 0
    chunks_indexed: int = 0
    lost: list[LostRegion] = field(default_factory=list)
    footer: bool = False
    index_used: bool = False
    orphan_messages: int = 0

    @property
    def damaged(self) -> bool:
        return bool(self.lost or self.orphan_messages)

    def damage(self) -> dict[str, Any]:
        """A JSON-able account of what was lost (docs/log_format.md, "Damaged files")."""
        return {
            "chunks_read": self.chunks_read,
            "chunks_lost": sum(1 for r in self.lost if r.reason.startswith("chunk")),
            "chunks_in_index": self.chunks_indexed,
            "index_used": self.index_used,
            "footer": self.footer,
            "lost": [r.as_dict() for r in self.lost],
            "orphan_messages": self.orphan_messages,
        }


def _chunk_index(data: bytes) -> list[ChunkSpan]:
    """The chunk index of the summary section, or [] when the footer/summary is unusable: of each
    Chunk Index record only its leading times and offset (its per-channel offsets, ten bytes
    for each of a large fleet's ~600 channels, are not read: that map cost a third of a scan)."""
    n = len(data)
    if n < 8 + 9 + 20 + 8 or data[-8:] != MAGIC:
        return []
    footer_at = n - 8 - 9 - 20
    if data[footer_at] != _OP_FOOTER:
        return []
    summary_start = _U64.unpack_from(data, footer_at + 9)[0]
    if not 8 <= summary_start < footer_at:
        return []
    out: list[ChunkSpan] = []
    pos = summary_start
    try:
        while pos < footer_at:
            op, length = data[pos], _U64.unpack_from(data, pos + 1)[0]
            end = pos + 9 + length
            if end > footer_at:
                return []
            if op == _OP_CHUNK_INDEX:
                if end - pos < 9 + _SPAN.size:
                    return []
                out.append(ChunkSpan(*_SPAN.unpack_from(data, pos + 9)))
            pos = end
    except _BAD:
        return []
    return out


def _read_chunk(content: bytes) -> tuple[Chunk | None, list[Any] | None, str]:
    """(chunk header, its records or None when damaged, reason)."""
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(content)))
    except _BAD:
        return None, None, "chunk header unreadable"
    if chunk.compression not in _COMPRESSIONS:
        return chunk, None, f"chunk compression {chunk.compression!r} unknown"
    try:
        return chunk, _chunk_records(chunk), ""
    except _BAD as err:
        return chunk, None, f"chunk damaged ({type(err).__name__})"


def _chunk_records(chunk: Chunk) -> list[Any]:
    """The Schema, Channel and Message records of a chunk, its CRC checked (when set).

    The same records as `mcap.stream_reader.breakup_chunk(chunk, validate_crc=True)`, read
    with struct from one buffer instead of a stream object per field: ~8× faster, which is
    most of what reading a full-rate log back costs.
    """
    if chunk.compression == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        raw = lz4.frame.decompress(chunk.data)
    else:
        raw = chunk.data
    if len(raw) != chunk.uncompressed_size:
        raise ValueError(f"chunk holds {len(raw)} bytes, its header says "
                         f"{chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(raw) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    records: list[Any] = []
    add, n, pos = records.append, len(raw), 0
    unpack_u64, unpack_msg = _U64.unpack_from, _MESSAGE.unpack_from
    while pos < n:
        op = raw[pos]
        end = pos + 9 + unpack_u64(raw, pos + 1)[0]
        if end > n:
            raise ValueError("record runs past the end of its chunk")
        if op == _OP_MESSAGE:
            if end - pos < 31:
                raise ValueError("message record shorter than its fixed fields")
            cid, seq, log_time, publish_time = unpack_msg(raw, pos + 9)
            add(Message(cid, log_time, raw[pos + 31:end], publish_time, seq))
        elif op == _OP_CHANNEL:
            add(Channel.read(ReadDataStream(io.BytesIO(raw[pos + 9:end]))))
        elif op == _OP_SCHEMA:
            add(Schema.read(ReadDataStream(io.BytesIO(raw[pos + 9:end]))))
        pos = end
    return records


def _plausible_chunk(data: bytes, pos: int) -> bool:
    """A chunk record starts at pos and its content passes the CRC check."""
    n = len(data)
    if pos + 9 > n or data[pos] != _OP_CHUNK:
        return False
    length = _U64.unpack_from(data, pos + 1)[0]
    if pos + 9 + length > n or length < 8 + 8 + 8 + 4 + 4 + 8:
        return False
    _, records, _ = _read_chunk(data[pos + 9: pos + 9 + length])
    return records is not None


def _resync(data: bytes, pos: int, starts: list[int]) -> int | None:
    """The next offset after pos where a whole chunk begins (index first, then a scan)."""
    for s in starts:
        if s > pos:
            return s
    q = data.find(bytes([_OP_CHUNK]), pos + 1)
    while q != -1:
        if _plausible_chunk(data, q):
            return q
        q = data.find(bytes([_OP_CHUNK]), q + 1)
    return None


def scan(data: bytes) -> Scan:
    """Every readable record of an MCAP file, the damaged parts named (see module doc)."""
    out = Scan()
    index = _chunk_index(data)
    out.chunks_indexed = len(index)
    out.index_used = bool(index)
    starts = sorted(ci.chunk_start_offset for ci in index)
    index_by_start = {ci.chunk_start_offset: ci for ci in index}
    n = len(data)
    pos = len(MAGIC) if data[: len(MAGIC)] == MAGIC else 0
    pending: list[Message] = []
    while pos < n:
        if pos + 9 > n:
            out.lost.append(LostRegion(pos, n - pos, "file ends inside a record (cut short)"))
            break
        op = data[pos]
        length = _U64.unpack_from(data, pos + 1)[0]
        end = pos + 9 + length
        if op == 0 or op > _MAX_OPCODE or end > n:
            nxt = _resync(data, pos, starts)
            ci = index_by_start.get(pos)
            if nxt is None:
                reason = "file ends inside a record (cut short)" if op and op <= _MAX_OPCODE \
                    else "unreadable bytes to the end of the file"
                out.lost.append(_region(pos, n - pos, reason, ci))
                break
            out.lost.append(_region(pos, nxt - pos, "unreadable record header", ci))
            pos = nxt
            continue
        if op not in _READ_OPS:  # message indexes above all: one per channel and chunk
            pos = end
            continue
        content = data[pos + 9:end]
        try:
            if op == _OP_CHUNK:
                chunk, records, reason = _read_chunk(content)
                if records is None:
                    ci = index_by_start.get(pos)
                    lost = LostRegion(pos, end - pos, reason)
                    if chunk is not None:
                        lost.t_start_ns, lost.t_end_ns = (chunk.message_start_time,
                                                          chunk.message_end_time)
                    elif ci is not None:
                        lost.t_start_ns, lost.t_end_ns = (ci.message_start_time,
                                                          ci.message_end_time)
                    out.lost.append(lost)
                else:
                    out.chunks_read += 1
                    channels, messages = out.channels, out.messages
                    for rec in records:  # _take, inlined for messages (most records)
                        if type(rec) is Message:
                            (messages if rec.channel_id in channels else pending).append(rec)
                        else:
                            _take(out, rec, pending)
            elif op == _OP_SCHEMA:
                _take(out, Schema.read(ReadDataStream(io.BytesIO(content))), pending)
            elif op == _OP_CHANNEL:
                _take(out, Channel.read(ReadDataStream(io.BytesIO(content))), pending)
            elif op == _OP_MESSAGE:
                _take(out, Message.read(ReadDataStream(io.BytesIO(content)), length), pending)
            elif op == _OP_METADATA:
                out.metadata.append(Metadata.read(ReadDataStream(io.BytesIO(content))))
            elif op == _OP_FOOTER:
                out.footer = True
                break
        except _BAD:
            out.lost.append(LostRegion(pos, end - pos, f"record (opcode {op}) unreadable"))
        pos = end
    for msg in pending:  # messages whose channel record came later (the summary) or never
        if msg.channel_id in out.channels:
            out.messages.append(msg)
        else:
            out.orphan_messages += 1
    return out


def _region(pos: int, length: int, reason: str, ci: ChunkSpan | None) -> LostRegion:
    r = LostRegion(pos, length, reason)
    if ci is not None:
        r.t_start_ns, r.t_end_ns = ci.message_start_time, ci.message_end_time
    return r


def _take(out: Scan, rec: Any, pending: list[Message]) -> None:
    if isinstance(rec, Schema):
        out.schemas.setdefault(rec.id, rec)
    elif isinstance(rec, Channel):
        out.channels.setdefault(rec.id, rec)
    elif isinstance(rec, Message):
        if rec.channel_id in out.channels:
            out.messages.append(rec)
        else:
            pending.append(rec)


def repair(src: str | Path, dst: str | Path) -> Scan:
    """Write every message, schema, channel and metadata record `scan` recovers from src as a
    complete MCAP file dst (chunked, ZSTD, with summary and index). Returns the scan."""
    from mcap.writer import CompressionType, Writer

    s = scan(Path(src).read_bytes())
    with Path(dst).open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="fiedler log repair")
        schema_ids = {sid: w.register_schema(sc.name, sc.encoding, sc.data)
                      for sid, sc in sorted(s.schemas.items())}
        channel_ids = {
            cid: w.register_channel(ch.topic, ch.message_encoding,
                                    schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
            for cid, ch in sorted(s.channels.items())
        }
        for m in sorted(s.messages, key=lambda m: m.log_time):
            w.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time,
                          m.sequence)
        for md in s.metadata:
            w.add_metadata(md.name, dict(md.metadata))
        if s.damaged or not s.footer:
            w.add_metadata("repair", {"source": str(src), **{
                k: str(v) for k, v in s.damage().items()}})
        w.finish()
    return s
