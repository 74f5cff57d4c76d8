"""A recorder that is behind still stops on time and finishes its file (issue 17).

The recorder used to read everything through FIFO channels that only its own thread empties.
With them full (a recorder behind on a loaded machine), its own Zenoh calls waited for space
that only the waiting thread could make: its status put (delivered to its own subscribers),
even declaring a listener. The README run lost its footer that way (SIGKILL after the 20 s
stop deadline). Here a tiny channel, a slow writer and a flood from a real outside session make
"behind" certain, from before the recorder has finished declaring.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh
from e2e_support import plain_config
from fiedler.agent.config import load_config
from fiedler.agent.net import transport, wire
from fiedler.agent.runtime import recorder as rec_mod
from mcap.reader import make_reader

CONFIG = Path(__file__).parent / "configs" / "runtime_three.yaml"
STOP_BOUND_S = 5.0  # [s] issue 17: the summary and footer within 5 s of the stop


@pytest.mark.e2e
@pytest.mark.light  # one in-process recorder and one flooding session
def test_a_recorder_behind_its_channel_stops_and_writes_its_footer(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rec_mod, "RING_CAPACITY", 4)
    monkeypatch.setattr(rec_mod, "DRAIN_BATCH", 1)
    monkeypatch.setattr(rec_mod, "IDLE_SLEEP_S", 0.01)
    cfg = load_config(CONFIG)
    keys = wire.KeySpace(f"stop{time.monotonic_ns()}")
    port = transport.free_tcp_ports(1)[0]
    ep = transport.tcp_endpoint(port)
    out = tmp_path / "behind.mcap"
    stop = threading.Event()
    rs = zenoh.open(plain_config(listen=[ep]))
    flood = zenoh.open(plain_config(listen=[], connect=[ep]))
    try:
        recorder = rec_mod.Recorder(rs, keys, cfg, out, stop=stop)
        worker = threading.Thread(target=recorder.run, daemon=True)
        worker.start()
        pub = flood.declare_publisher(keys.mocap)
        t0 = time.monotonic()
        frame = 0
        # 3 s of a flood far beyond what one message per 10 ms loop drains: the FIFO stays
        # full across several of the recorder's 0.5 s status puts.
        while time.monotonic() - t0 < 3.0:
            for _ in range(20):
                pub.put(wire.encode_mocap_frame([wire.encode(wire.MocapPose(
                    1, frame, frame * 0.01, time.time(), 0.0, 0.0, 0.0))]))
                frame += 1
            time.sleep(0.005)
        t_stop = time.monotonic()
        stop.set()
        worker.join(STOP_BOUND_S + rec_mod.STOP_DRAIN_MAX_S)
        stopped_in = time.monotonic() - t_stop
        alive = worker.is_alive()
        pub.undeclare()
    finally:
        flood.close()
        if not stop.is_set() or not worker.is_alive():
            rs.close()  # a stuck recorder's session is left to the process: closing it hangs
    assert not alive, "the recorder is stuck"
    assert stopped_in < STOP_BOUND_S
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()  # the stock reader: needs the footer
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count > 0


def _record_frames(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, frames: int,
                   leave: bool) -> tuple[bool, dict[str, int]]:
    """A real recorder hears `frames` MocapFrames from an outside session that holds the
    mocap's liveliness token, then is asked to stop, with that token gone (leave) or still
    declared. The drain after a stop is made a minute long, so only the early end can end it
    within the join below. Returns (the recorder ended, its counts)."""
    monkeypatch.setattr(rec_mod, "STOP_DRAIN_S", 60.0)
    monkeypatch.setattr(rec_mod, "STOP_DRAIN_MAX_S", 60.0)
    cfg = load_config(CONFIG)
    keys = wire.KeySpace(f"quiet{time.monotonic_ns()}")
    ep = transport.tcp_endpoint(transport.free_tcp_ports(1)[0])
    stop = threading.Event()
    rs = zenoh.open(plain_config(listen=[ep]))
    mocap = zenoh.open(plain_config(listen=[], connect=[ep]))
    recorder = rec_mod.Recorder(rs, keys, cfg, tmp_path / "quiet.mcap", stop=stop)
    worker = threading.Thread(target=recorder.run, daemon=True)
    try:
        token = mocap.liveliness().declare_token(keys.alive("mocap", "0"))
        worker.start()
        while recorder.counts.get("event.join", 0) < 1:  # the recorder hears the mocap
            time.sleep(0.01)
        pub = mocap.declare_publisher(keys.mocap)
        for frame in range(frames):
            pub.put(wire.encode_mocap_frame([wire.encode(wire.MocapPose(
                1, frame, frame * 0.01, time.time(), 0.0, 0.0, 0.0))]))
            time.sleep(0.002)
        if leave:  # as `fiedler run` does: every other process has ended before the recorder
            token.undeclare()
            mocap.close()
        stop.set()
        # 10 s: 100 times the quiet window, a sixth of the drain it would otherwise wait
        worker.join(10.0)
        ended = not worker.is_alive()
    finally:
        if not mocap.is_closed():
            mocap.close()  # the token goes: the early end lets the recorder finish now
        worker.join(30.0)
        rs.close()
    return ended, dict(recorder.counts)


@pytest.mark.e2e
@pytest.mark.light
def test_a_stopped_recorder_ends_at_once_when_every_publisher_is_gone_and_keeps_every_frame(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`fiedler run` stops the recorder last: with every token gone and nothing arriving,
    nothing is left in flight, and the recorder need not wait out its drain (0.5 s a run)."""
    ended, counts = _record_frames(tmp_path, monkeypatch, 200, leave=True)
    assert ended, "the recorder waited out its drain with every publisher gone"
    assert counts.get("MocapPose") == 200, counts  # every frame made it into the log
    with (tmp_path / "quiet.mcap").open("rb") as f:
        assert make_reader(f).get_summary() is not None  # the footer is written


@pytest.mark.e2e
@pytest.mark.light
def test_a_stopped_recorder_keeps_draining_while_a_publisher_is_alive(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`fiedler record` stopped beside a running fleet: recoveries may still come, so the
    recorder drains for STOP_DRAIN_S (a minute here) rather than ending at the first lull."""
    ended, counts = _record_frames(tmp_path, monkeypatch, 50, leave=False)
    assert not ended, "the recorder ended early although the mocap was still alive"
    assert counts.get("MocapPose") == 50, counts
