"""A chunked MCAP writer whose per-message cost is one struct pack and two appends.

`mcap.writer.Writer` builds a `Message` dataclass, a record through a seeking BytesIO and a
per-message index tuple for every message: 3.7 µs a message, which at full-rate logging
(~3,700 messages per simulated second for six robots) was a quarter of `fiedler simulate`.
This writer lays out the same records in the same places (MCAP spec: magic, header,
chunks each followed by their message indexes, metadata, data end, a summary with schemas,
channels, statistics, chunk and metadata indexes, summary offsets, footer, magic), and
serialises every record but Message with the `mcap` package's own record classes, so the
stock reader and `agent/log/mcap_recover.py` read it unchanged (tests/test_mcap_writer.py reads
its files back with `mcap.reader`, CRCs checked).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, 2 times
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def _record(rec: McapRecord) -> bytes:
    rb = RecordBuilder()
    rec.write(rb)
    return rb.end()


def _message_index(channel_id: int, times: list[int], offsets: list[int]) -> bytes:
    n = len(times)
    pairs = [0] * (2 * n)
    pairs[0::2] = times
    pairs[1::2] = offsets
    return struct.pack(f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 2 + 4 + 16 * n, channel_id,
                       16 * n, *pairs)


class ChunkedWriter:
    """Write an MCAP file to a binary stream: the subset of `mcap.writer.Writer`'s interface
    the log writer uses, plus `add_messages` for a whole batch."""

    def __init__(self, stream: IO[bytes], *, chunk_size: int, compression: str) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor().compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        else:
            self._compress = None
        self._stream = stream
        self._chunk_size = chunk_size
        self._compression = "" if compression == "none" else compression
        self._offset = 0  # bytes written to the stream so far
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._t_start: int | None = None
        self._t_end = 0
        self._buf = bytearray()  # the open chunk's records
        self._times: dict[int, list[int]] = {}  # channel → log times in the open chunk
        self._offsets: dict[int, list[int]] = {}  # channel → record offsets in the open chunk

    # -- the records ----------------------------------------------------------------------

    def _emit(self, data: bytes) -> None:
        self._stream.write(data)
        self._offset += len(data)

    def start(self, profile: str, library: str) -> None:
        self._emit(MAGIC)
        self._emit(_record(Header(profile, library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._buf += _record(schema)
        return schema.id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id,
                          metadata=dict(metadata))
        self._channels.append(channel)
        self._channel_counts[channel.id] = 0
        self._times[channel.id] = []
        self._offsets[channel.id] = []
        self._buf += _record(channel)
        return channel.id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        buf = self._buf
        self._times[channel_id].append(log_time)
        self._offsets[channel_id].append(len(buf))
        buf += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id,
                                  sequence, log_time, publish_time)
        buf += data
        if len(buf) > self._chunk_size:
            self._finish_chunk()

    def add_messages(self, messages: Iterable[tuple[int, int, int, bytes]]) -> None:
        """(channel id, sequence, log time = publish time [ns], data) each, in order."""
        buf, times, offsets = self._buf, self._times, self._offsets
        pack, op, fixed, limit = _MESSAGE_HEAD.pack, Opcode.MESSAGE, _MESSAGE_FIXED, \
            self._chunk_size
        for cid, seq, ns, data in messages:
            times[cid].append(ns)
            offsets[cid].append(len(buf))
            buf += pack(op, fixed + len(data), cid, seq, ns, ns)
            buf += data
            if len(buf) > limit:
                self._finish_chunk()
                buf = self._buf

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._finish_chunk()
        rec = _record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=self._offset, length=len(rec),
                                                    name=name))
        self._emit(rec)

    def flush(self) -> None:
        """Close the open chunk (a chunk with no messages is kept open) and flush the stream."""
        self._finish_chunk()
        self._stream.flush()

    def _finish_chunk(self) -> None:
        used = [cid for cid, ts in self._times.items() if ts]
        if not used:
            return
        raw = bytes(self._buf)
        t0 = min(min(self._times[c]) for c in used)
        t1 = max(max(self._times[c]) for c in used)
        data = raw if self._compress is None else self._compress(raw)
        chunk = _record(Chunk(compression=self._compression, data=data, message_start_time=t0,
                              message_end_time=t1, uncompressed_crc=zlib.crc32(raw),
                              uncompressed_size=len(raw)))
        start = self._offset
        self._emit(chunk)
        index_start = self._offset
        index_offsets: dict[int, int] = {}
        parts = []
        at = index_start
        for cid in used:
            rec = _message_index(cid, self._times[cid], self._offsets[cid])
            index_offsets[cid] = at
            at += len(rec)
            parts.append(rec)
            self._channel_counts[cid] += len(self._times[cid])
            self._times[cid] = []
            self._offsets[cid] = []
        self._emit(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=t0, message_end_time=t1, chunk_start_offset=start,
            chunk_length=len(chunk), message_index_offsets=index_offsets,
            message_index_length=at - index_start, compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(raw)))
        self._t_start = t0 if self._t_start is None else min(self._t_start, t0)
        self._t_end = max(self._t_end, t1)
        self._buf = bytearray()

    def finish(self) -> None:
        """Write the last chunk, the data end, the summary and the footer."""
        self._finish_chunk()
        self._emit(_record(DataEnd(0)))
        summary_start = self._offset
        groups: list[tuple[int, bytes]] = [
            (Opcode.SCHEMA, b"".join(_record(s) for s in self._schemas)),
            (Opcode.CHANNEL, b"".join(_record(c) for c in self._channels)),
            (Opcode.STATISTICS, _record(Statistics(
                message_count=sum(self._channel_counts.values()), schema_count=len(self._schemas),
                channel_count=len(self._channels), attachment_count=0,
                metadata_count=len(self._metadata_indexes),
                chunk_count=len(self._chunk_indexes),
                message_start_time=self._t_start or 0, message_end_time=self._t_end,
                channel_message_counts=dict(self._channel_counts)))),
            (Opcode.CHUNK_INDEX, b"".join(_record(i) for i in self._chunk_indexes)),
            (Opcode.ATTACHMENT_INDEX, b""),
            (Opcode.METADATA_INDEX, b"".join(_record(i) for i in self._metadata_indexes)),
        ]
        summary = bytearray()
        offsets = []
        for opcode, body in groups:
            offsets.append(SummaryOffset(group_opcode=opcode,
                                         group_start=summary_start + len(summary),
                                         group_length=len(body)))
            summary += body
        offset_start = summary_start + len(summary)
        for o in offsets:
            summary += _record(o)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                     offset_start), crc)
        self._emit(bytes(summary))
        self._emit(_record(Footer(summary_start=summary_start,
                                  summary_offset_start=offset_start, summary_crc=crc)))
        self._emit(MAGIC)
