"""Damaged MCAP files: every chunk the damage did not touch is read, the loss is named, and
`fiedler log repair` turns a killed recorder's file into one a stock MCAP reader opens."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from fiedler.agent.log.reader import read_log
from fiedler.agent.report.metrics import compute_metrics
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from test_recording import write_synthetic
from typer.testing import CliRunner


@pytest.fixture(scope="module")
def log_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("damage") / "run.mcap"
    write_synthetic(path, n_frames=200, chunk_size=8 * 1024)
    return path


def chunk_message_counts(path: Path) -> list[tuple[int, int, int]]:
    """(offset, length, messages) of every chunk, read with the stock mcap reader."""
    data = path.read_bytes()
    with path.open("rb") as f:
        index = make_reader(f).get_summary().chunk_indexes
    out = []
    for ci in sorted(index, key=lambda c: c.chunk_start_offset):
        stream = io.BytesIO(data[ci.chunk_start_offset: ci.chunk_start_offset + ci.chunk_length])
        chunk = next(iter(StreamReader(stream, skip_magic=True, emit_chunks=True).records))
        assert isinstance(chunk, Chunk)
        n = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
        out.append((ci.chunk_start_offset, ci.chunk_length, n))
    return out


def flipped(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0xFF
    return bytes(b)


def test_one_flipped_byte_in_a_middle_chunk_costs_that_chunk_only(
    log_path: Path, tmp_path: Path
) -> None:
    full = read_log(log_path)
    chunks = chunk_message_counts(log_path)
    assert len(chunks) >= 6
    total = sum(n for *_, n in chunks)
    off, length, n_mid = chunks[len(chunks) // 2]
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(flipped(log_path.read_bytes(), off + length // 2))  # inside its data
    log = read_log(bad)
    assert full.message_count == total
    assert log.message_count == total - n_mid  # every other chunk's messages
    assert log.damage is not None and log.damage["chunks_lost"] == 1
    (lost,) = log.damage["lost"]
    assert lost["offset"] == off and lost["t_start_s"] is not None
    # The messages after the damage are there (the old reader stopped at the damage).
    assert log.t_end == pytest.approx(full.t_end)
    m = compute_metrics(log)
    assert m["checks"]["log_complete"] is False and "log_complete" in m["verdict"]["failed"]


def test_damaged_record_length_is_skipped_by_the_index_or_a_forward_scan(
    log_path: Path, tmp_path: Path
) -> None:
    chunks = chunk_message_counts(log_path)
    total = sum(n for *_, n in chunks)
    off, _, n_mid = chunks[len(chunks) // 2]
    data = log_path.read_bytes()
    bad = flipped(data, off + 8)  # the high byte of the chunk's u64 length: points past EOF
    with_index = tmp_path / "len.mcap"
    with_index.write_bytes(bad)
    assert read_log(with_index).message_count == total - n_mid
    # No index (file cut after the last chunk, as a killed writer leaves it): forward scan.
    last_off, last_len, _ = chunks[-1]
    no_index = tmp_path / "len_noindex.mcap"
    no_index.write_bytes(bad[: last_off + last_len])
    log = read_log(no_index)
    assert log.truncated
    assert log.message_count == total - n_mid


def test_two_hundred_flipped_bytes_still_yield_the_untouched_chunks(
    log_path: Path, tmp_path: Path
) -> None:
    chunks = chunk_message_counts(log_path)
    total = sum(n for *_, n in chunks)
    k = len(chunks) // 5
    off, _, n_hit = chunks[k]
    data = bytearray(log_path.read_bytes())
    for i in range(200):
        data[off + 60 + i] ^= 0x5A
    bad = tmp_path / "burst.mcap"
    bad.write_bytes(bytes(data))
    log = read_log(bad)
    assert log.message_count == total - n_hit


def test_repair_makes_a_killed_writers_file_open_in_a_stock_reader(
    log_path: Path, tmp_path: Path
) -> None:
    chunks = chunk_message_counts(log_path)
    off, length, _ = chunks[-3]
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(log_path.read_bytes()[: off + length // 2])  # killed mid-chunk
    with cut.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - any mcap error
        list(make_reader(f).iter_messages())
    fixed = tmp_path / "fixed.mcap"
    from fiedler.agent.cli.main import app

    res = CliRunner().invoke(app, ["log", "repair", str(cut), str(fixed)])
    assert res.exit_code == 0, res.output
    expected = sum(n for *_, n in chunks[:-3])
    with fixed.open("rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n == expected
    log = read_log(fixed)
    assert not log.truncated and log.message_count == expected
    assert "repair" in res.output.lower()
