"""agent/log/mcap_writer.py against the `mcap` package: the stock reader (CRCs checked) must read
back exactly what was written, with the same summary the stock writer produces."""

from __future__ import annotations

import io
import random

import pytest
import zstandard
from fiedler.agent.log.mcap_recover import scan
from fiedler.agent.log.mcap_writer import ChunkedWriter
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, Message, MessageIndex
from mcap.writer import CompressionType, Writer

_STOCK = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _write(writer, messages, n_channels: int, flush_at: set[int]) -> None:
    writer.start(profile="", library="test")
    writer.add_metadata("first", {"a": "1"})
    sid = writer.register_schema("s", "jsonschema", b"{}")
    cids = [writer.register_channel(f"/c{i}", "json", sid, {"i": str(i)})
            for i in range(n_channels)]
    for k, (ch, ns, seq, data) in enumerate(messages):
        if k in flush_at:
            writer.flush()
        writer.add_message(cids[ch], ns, data, ns, seq)
    writer.add_metadata("last", {"b": "2"})
    writer.finish()


def _read(data: bytes):
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    msgs = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, ch, m in reader.iter_messages(log_time_order=False)]
    return reader.get_summary(), msgs, {name: dict(md.metadata) for name, md in
                                        ((m.name, m) for m in reader.iter_metadata())}


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("seed", range(4))
def test_stock_reader_reads_back_every_message_and_the_same_summary(compression, seed):
    rng = random.Random(seed)
    n_channels = rng.randint(1, 7)
    messages = [(rng.randrange(n_channels), rng.randrange(10**12), rng.randrange(2**32),
                 rng.randbytes(rng.randrange(0, 300))) for _ in range(rng.randint(0, 3000))]
    flush_at = {rng.randrange(len(messages) + 1) for _ in range(3)}
    chunk_size = rng.choice([1, 500, 4096, 1 << 20])

    ours = io.BytesIO()
    _write(ChunkedWriter(ours, chunk_size=chunk_size, compression=compression), messages,
           n_channels, flush_at)
    stock = io.BytesIO()
    _write(Writer(stock, chunk_size=chunk_size, compression=_STOCK[compression]), messages,
           n_channels, flush_at)

    s_ours, m_ours, md_ours = _read(ours.getvalue())
    s_stock, m_stock, md_stock = _read(stock.getvalue())
    assert m_ours == m_stock == [(f"/c{c}", ns, ns, seq, d) for c, ns, seq, d in messages]
    assert md_ours == md_stock == {"first": {"a": "1"}, "last": {"b": "2"}}
    a, b = s_ours.statistics, s_stock.statistics
    for name in ("message_count", "schema_count", "channel_count", "chunk_count",
                 "metadata_count", "message_start_time", "message_end_time"):
        assert getattr(a, name) == getattr(b, name), name
    assert dict(a.channel_message_counts) == {k: v for k, v in b.channel_message_counts.items()
                                              if v}
    assert [(c.message_start_time, c.message_end_time, c.uncompressed_size)
            for c in s_ours.chunk_indexes] == [
        (c.message_start_time, c.message_end_time, c.uncompressed_size)
        for c in s_stock.chunk_indexes]
    assert {c.id: (c.topic, c.metadata) for c in s_ours.channels.values()} == {
        c.id: (c.topic, c.metadata) for c in s_stock.channels.values()}

    # The project's own chunk-by-chunk reader sees an undamaged file with every message.
    s = scan(ours.getvalue())
    assert not s.damaged and s.footer and s.index_used
    assert len(s.messages) == len(messages)


def test_message_index_points_at_each_message():
    """Readers seek by the message indexes (Foxglove does): each entry must name the offset of
    a Message record of its channel, with its log time, inside the decompressed chunk."""
    out = io.BytesIO()
    messages = [(k % 3, 1000 * k, k, f"m{k}".encode()) for k in range(500)]
    _write(ChunkedWriter(out, chunk_size=700, compression="zstd"), messages, 3, set())
    data = out.getvalue()
    summary = make_reader(io.BytesIO(data), validate_crcs=True).get_summary()
    assert len(summary.chunk_indexes) > 5
    seen = 0
    for ci in summary.chunk_indexes:
        rec = data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(rec)))
        records = zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size)
        assert len(ci.message_index_offsets) == 3
        for cid, at in ci.message_index_offsets.items():
            assert data[at] == Opcode.MESSAGE_INDEX
            index = MessageIndex.read(ReadDataStream(io.BytesIO(data[at + 9:])))
            assert index.channel_id == cid and index.records
            for log_time, offset in index.records:
                assert records[offset] == Opcode.MESSAGE
                msg = Message.read(ReadDataStream(io.BytesIO(records[offset + 9:])),
                                   int.from_bytes(records[offset + 1: offset + 9], "little"))
                assert (msg.channel_id, msg.log_time) == (cid, log_time)
                seen += 1
    assert seen == len(messages)


def test_batch_equals_one_at_a_time():
    msgs = [(k % 4, 10 * k, k // 4, bytes([k % 251]) * (k % 17)) for k in range(2000)]
    one, batch = io.BytesIO(), io.BytesIO()
    for out, use_batch in ((one, False), (batch, True)):
        w = ChunkedWriter(out, chunk_size=1000, compression="zstd")
        w.start(profile="", library="t")
        sid = w.register_schema("s", "jsonschema", b"{}")
        cids = [w.register_channel(f"/c{i}", "json", sid, {}) for i in range(4)]
        if use_batch:
            w.add_messages((cids[c], seq, ns, d) for c, ns, seq, d in msgs)
        else:
            for c, ns, seq, d in msgs:
                w.add_message(cids[c], ns, d, ns, seq)
        w.finish()
    assert one.getvalue() == batch.getvalue()


def test_unknown_compression_is_refused():
    with pytest.raises(ValueError, match="compression"):
        ChunkedWriter(io.BytesIO(), chunk_size=10, compression="gzip")


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_chunk_reader_returns_what_mcaps_breakup_chunk_returns(compression):
    """mcap_recover reads chunks with struct; mcap's own breakup_chunk is the oracle."""
    from fiedler.agent.log.mcap_recover import _chunk_records
    from mcap.stream_reader import breakup_chunk

    rng = random.Random(7)
    messages = [(rng.randrange(3), rng.randrange(10**9), rng.randrange(2**32),
                 rng.randbytes(rng.randrange(0, 200))) for _ in range(1500)]
    out = io.BytesIO()
    _write(ChunkedWriter(out, chunk_size=3000, compression=compression), messages, 3, set())
    data = out.getvalue()
    summary = make_reader(io.BytesIO(data)).get_summary()
    for ci in summary.chunk_indexes:
        rec = data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(rec)))
        assert _chunk_records(chunk) == breakup_chunk(chunk, validate_crc=True)
        damaged = Chunk(**{**chunk.__dict__, "uncompressed_crc": chunk.uncompressed_crc ^ 1})
        with pytest.raises(ValueError):
            _chunk_records(damaged)
